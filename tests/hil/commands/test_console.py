"""The ``hil`` command's end (:func:`hil.cli.console`): once the command is done the process
ends without the interpreter's teardown, and loses nothing for it: its exit status, its buffered
output, its exit functions, a thread it left running."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def _console(script: str, *argv: str) -> subprocess.CompletedProcess[str]:
    """``script`` (Python, run first), then ``hil ARGV`` by :func:`hil.cli.console`, in a new
    interpreter; stdout and stderr are pipes (buffered, not a terminal)."""
    code = textwrap.dedent(script) + "\nimport sys\nsys.argv = ['hil', *sys.argv[1:]]\n"
    code += "from hil.cli import console\nconsole()\n"
    return subprocess.run(
        [sys.executable, "-c", code, *argv],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )


def test_the_exit_status_is_the_commands() -> None:
    ok = _console("", "check", "scenarios/motor_step.toml")
    assert ok.returncode == 0, ok.stderr
    assert "motor_step" in ok.stdout  # what it printed, through a pipe, is all there
    usage = _console("", "no-such-command")
    assert usage.returncode == 2  # argparse's SystemExit(2)
    assert "invalid choice" in usage.stderr
    helped = _console("", "--help")
    assert helped.returncode == 0
    assert "COMMAND" in helped.stdout


def test_a_bad_file_is_status_1_with_its_message(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant\n")
    out = _console("", "check", str(bad))
    assert out.returncode == 1
    assert str(bad) in out.stdout + out.stderr


def test_exit_functions_run_and_output_is_flushed(tmp_path: Path) -> None:
    mark = tmp_path / "atexit"
    out = _console(
        f"""
        import atexit, sys
        sys.stdout.write("written before, still buffered")
        atexit.register(lambda: open({str(mark)!r}, "w").write("ran"))
        """,
        "--help",
    )
    assert out.returncode == 0
    assert out.stdout.startswith("written before, still buffered")
    assert mark.read_text() == "ran"


def test_a_thread_left_running_is_waited_for(tmp_path: Path) -> None:
    mark = tmp_path / "thread"
    out = _console(
        f"""
        import threading, time
        def late():
            time.sleep(0.5)
            open({str(mark)!r}, "w").write("done")
        threading.Thread(target=late).start()
        """,
        "--help",
    )
    assert out.returncode == 0
    assert mark.read_text() == "done"


def test_an_exception_ends_as_python_ends_it() -> None:
    out = _console(
        """
        import hil.cli
        def broken(argv=None):
            raise RuntimeError("broken on purpose")
        hil.cli.main = broken
        """,
    )
    assert out.returncode == 1
    assert "RuntimeError: broken on purpose" in out.stderr


def test_the_interpreter_is_not_torn_down() -> None:
    """What it saves: an object of the command's modules is not finalized (a plain exit of the
    same script finalizes it: the probe works)."""
    probe = """
        import os, sys
        class Probe:
            def __del__(self):
                os.write(2, b"torn down")
        kept = Probe()
        """
    plain = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(probe) + "sys.exit(0)\n"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "torn down" in plain.stderr
    out = _console(probe, "--help")
    assert out.returncode == 0
    assert "torn down" not in out.stderr


def test_exit_codes_of_systemexit_as_python_gives_them() -> None:
    for raised, status, said in (("None", 0, ""), ("'no drives found'", 1, "no drives found")):
        out = _console(
            f"""
            import hil.cli
            def ends(argv=None):
                raise SystemExit({raised})
            hil.cli.main = ends
            """
        )
        assert out.returncode == status, raised
        assert said in out.stderr


#: a stdout on a full disk: what it is given fails at the flush (ENOSPC)
FULL_DISK_STDOUT = """
import errno, io, sys
class FullDisk(io.StringIO):
    def flush(self):
        if self.getvalue():
            raise OSError(errno.ENOSPC, "No space left on device")
sys.stdout = FullDisk()
"""


def test_output_that_cannot_be_written_is_said_with_status_120() -> None:
    """A full disk under stdout, found at the last flush: said on stderr, status 120 (what
    Python's own exit gives) for a command that succeeded, not its 0."""
    out = _console(FULL_DISK_STDOUT, "--help")
    assert out.returncode == 120
    assert "the standard output could not be written" in out.stderr
    assert "No space left on device" in out.stderr
    # a command that failed keeps its own status (it says more than the output's)
    failed = _console(
        FULL_DISK_STDOUT
        + textwrap.dedent(
            """
            import hil.cli
            def fails(argv=None):
                print("some output")
                return 3
            hil.cli.main = fails
            """
        )
    )
    assert failed.returncode == 3
    assert "the standard output could not be written" in failed.stderr
