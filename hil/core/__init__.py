"""The ground floor: the error tree (:mod:`~hil.core.errors`), the scenario configuration and its
validation (:mod:`~hil.core.config`), the specification's targets and verdicts
(:mod:`~hil.core.spec`).

Imports nothing of the bench; every other package may import it.
"""

__all__: list[str] = []
