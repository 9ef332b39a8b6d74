"""``hil vcan -- COMMAND``: the command runs with vcan interfaces of its own (a user-mode kernel
where the host kernel has no vcan, a network namespace where it has), its stdout, stderr and
exit status come back as its own, and a timeout or Ctrl-C leaves no process behind (by pid)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from hil.commands.vcan import INSTALL_HINT, TIMEOUT_STATUS, UML_BINARY, choose_method, uml_kernel
from hil.core.errors import HilError

HIL = [sys.executable, "-m", "hil", "vcan"]


def _why_no_uml() -> str | None:
    """Why ``hil vcan --via uml`` cannot work here, or None."""
    try:
        uml_kernel()
    except HilError as err:
        return str(err)
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists() and "model name\t: UML" in cpuinfo.read_text():
        return "this is a user-mode kernel already (the netns variant runs here)"
    return None


def _why_no_netns() -> str | None:
    """Why ``hil vcan --via netns`` cannot work here, or None."""
    method, why = choose_method("auto")
    return None if method == "netns" else why


# Each behaviour is tested both ways where this machine offers them: the user-mode kernel on the
# host (no vcan here), the network namespace inside ``hil vcan`` (vcan and root there).
METHODS = [
    pytest.param(
        "uml", id="uml", marks=pytest.mark.skipif(bool(_why_no_uml()), reason=f"{_why_no_uml()}")
    ),
    pytest.param(
        "netns",
        id="netns",
        marks=[
            pytest.mark.socketcan,
            pytest.mark.skipif(bool(_why_no_netns()), reason=f"no netns: {_why_no_netns()}"),
        ],
    ),
]


@pytest.fixture(params=METHODS)
def via(request: pytest.FixtureRequest) -> list[str]:
    """``--via METHOD``: the way ``hil vcan`` gives the command its interfaces."""
    return ["--via", str(request.param)]


# Inside the command: which CAN interfaces exist and their MTU, a frame over vcan1 between two
# raw sockets (real SocketCAN), where it runs, one variable of the environment; stderr gets one
# line; exit 3.
PROBE = textwrap.dedent(
    """
    import json, os, socket, struct, sys
    net = "/sys/class/net"
    cans = sorted(n for n in os.listdir(net) if open(f"{net}/{n}/type").read().strip() == "280")
    a = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    b = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    a.bind(("vcan1",)); b.bind(("vcan1",)); b.settimeout(5)
    a.send(struct.pack("=IB3x8s", 0x123, 2, b"hi"))
    can_id, dlc, data = struct.unpack("=IB3x8s", b.recv(16))
    print(json.dumps({
        "interfaces": cans,
        "mtu": [int(open(f"{net}/{n}/mtu").read()) for n in cans],
        "frame": [can_id, data[:dlc].decode()],
        "cwd": os.getcwd(),
        "probe": os.environ.get("HIL_VCAN_PROBE"),
        "stdout_tty": sys.stdout.isatty(),
    }))
    print("only this on stderr", file=sys.stderr)
    sys.exit(3)
    """
)


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (children, their children ...)."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.add(pid)
    return alive


def _started_until(proc: subprocess.Popen[str], ready: Path, timeout: float = 60.0) -> set[int]:
    """Wait until the command inside made ``ready``; every process ``hil vcan`` started."""
    deadline = time.monotonic() + timeout
    while not ready.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"the command did not start within {timeout} s"
        time.sleep(0.1)
    started = _descendants(proc.pid)
    assert started, "hil vcan started no process?"
    return started


def test_command_runs_with_its_vcan_interfaces_its_streams_and_its_status(
    tmp_path: Path, via: list[str]
) -> None:
    before = _can_interfaces()
    out = subprocess.run(
        [*HIL, *via, "--interfaces", "3", "--", sys.executable, "-c", PROBE],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env=dict(os.environ, HIL_VCAN_PROBE="same environment"),
    )
    assert out.returncode == 3, out.stderr  # the command's status, not the kernel's (0)
    assert out.stderr == "only this on stderr\n"  # no kernel message mixed in
    assert json.loads(out.stdout) == {
        "interfaces": ["vcan0", "vcan1", "vcan2"],
        "mtu": [72, 72, 72],  # CAN FD frames pass
        "frame": [0x123, "hi"],
        "cwd": str(tmp_path),
        "probe": "same environment",
        "stdout_tty": False,  # a pipe here, a pipe there
    }
    assert _can_interfaces() == before  # the host's own (vcan0 inside hil vcan) untouched


def _can_interfaces() -> dict[str, tuple[str, str]]:
    """This namespace's CAN interfaces: name -> (ifindex, flags)."""
    net = Path("/sys/class/net")
    return {
        d.name: ((d / "ifindex").read_text(), (d / "flags").read_text())
        for d in sorted(net.iterdir())
        if (d / "type").read_text().strip() == "280"
    }


@pytest.mark.parametrize(
    ("command", "status", "says"),
    [
        (["sh", "-c", "kill -TERM $$"], 128 + signal.SIGTERM, ""),
        (["/nonexistent/command"], 127, "cannot run '/nonexistent/command'"),
        (["true"], 0, ""),
    ],
    ids=["killed-by-a-signal", "not-found", "success"],
)
def test_exit_status_is_the_commands(
    via: list[str], command: list[str], status: int, says: str
) -> None:
    out = subprocess.run([*HIL, *via, "--", *command], capture_output=True, text=True, timeout=120)
    assert out.returncode == status, out.stderr
    assert says in out.stderr
    assert "Traceback" not in out.stderr


def test_timeout_stops_the_command_and_the_kernel(tmp_path: Path, via: list[str]) -> None:
    ready = tmp_path / "ready"
    proc = subprocess.Popen(
        [*HIL, *via, "--timeout", "8", "--", "sh", "-c", f"touch {ready}; sleep 600"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        started = _started_until(proc, ready)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == TIMEOUT_STATUS, err
    assert "ran past --timeout 8 s" in err
    assert time.monotonic() - t0 < 20.0
    assert _alive(started) == set(), "left running after the timeout"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_stops_the_command_and_the_kernel(
    tmp_path: Path, via: list[str], sig: signal.Signals
) -> None:
    ready = tmp_path / "ready"
    proc = subprocess.Popen(
        [*HIL, *via, "--", "sh", "-c", f"touch {ready}; sleep 600"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        started = _started_until(proc, ready)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert "Traceback" not in err
    assert _alive(started) == set(), "left running after Ctrl-C"


def test_missing_kernel_names_the_install_command() -> None:
    out = subprocess.run(
        [*HIL, "--via", "uml", "--kernel", "/nonexistent/linux.uml", "--", "true"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "/nonexistent/linux.uml not found" in out.stderr
    assert INSTALL_HINT in out.stderr
    assert "Traceback" not in out.stderr
    assert UML_BINARY == "linux.uml"


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--interfaces", "0", "--", "true"], "--interfaces (=0) must be in [1, 16]"),
        (["--mem", "2X", "--", "true"], "--mem '2X': expected a size such as 512M or 2G"),
        (["--timeout", "-1", "--", "true"], "--timeout (=-1.0) must be > 0 s"),
        ([], "no command given"),
    ],
)
def test_bad_options_are_named(args: list[str], says: str) -> None:
    out = subprocess.run([*HIL, *args], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert says in out.stderr
    assert "Traceback" not in out.stderr
