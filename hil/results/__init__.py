"""What a run leaves, and what is made of it: the run directory's format
(:mod:`~hil.results.rundir`), traces and figures (:mod:`~hil.results.figures`), metrics, the
references a law followed, drawings of the mechanism, rerun recordings
(:mod:`~hil.results.rerun_recording`), plots, summaries and the report.

Reads what a run wrote and the models the run hands down; never rebuilds a plant or a law from the
configuration, never imports :mod:`hil.processes` or :mod:`hil.commands`.
"""

__all__: list[str] = []
