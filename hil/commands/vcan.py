"""``hil vcan -- COMMAND [ARGS...]``: run a command with real SocketCAN interfaces vcan0..vcanN-1,
even on a kernel without CAN.

- Where the host kernel has vcan (and ``hil vcan`` runs as root), the command runs in a private
  network namespace (``unshare --net``) with vcan interfaces of its own: a vcan0 of the host is
  never touched, and the namespace and its interfaces vanish with the command.
- Otherwise it boots Debian's ``user-mode-linux`` kernel (an ordinary process, no KVM) on the
  host's root file system (hostfs), loads the CAN modules of that package there, creates the
  interfaces and runs the command inside (:mod:`hil.commands._vcan_guest` is its process 1).
  Same working directory, same environment; stdin is ``/dev/null``. The command's stdout and
  stderr come back separately through two serial lines of that kernel (pipes on the host), none
  of the kernel's messages with them; its exit status is carried out in a file, since the
  kernel's own exit status is not the command's. One CPU, about a quarter of the host's speed
  (docs/bus.md has the measured costs).

Exit status: the command's; 124 when ``--timeout`` ran out, 130 on Ctrl-C (SIGINT) or SIGTERM,
2 when the kernel or a package is missing (the message says what to install). Either way, nothing
it started is left running: the kernel (or the namespace's processes) form a process group of
their own, killed as a whole.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from hil.commands._vcan_guest import MODULES
from hil.core.errors import ConfigError, HilError

__all__ = [
    "INSTALL_HINT",
    "VcanOptions",
    "choose_method",
    "host_has_vcan",
    "numba_cache_dir",
    "parse_size",
    "register",
    "run",
    "run_in_netns",
    "run_in_uml",
    "uml_kernel",
]

#: What the user-mode kernel path needs from the distribution (Debian, Ubuntu).
INSTALL_HINT = "apt-get install -y user-mode-linux kmod iproute2"
#: The user-mode kernel of Debian's package.
UML_BINARY = "linux.uml"
#: Exit status on timeout (as coreutils' ``timeout``) and on Ctrl-C.
TIMEOUT_STATUS = 124
INTERRUPT_STATUS = 130

_GUEST = Path(__file__).with_name("_vcan_guest.py")
_MODULES_ROOT = Path("/usr/lib/uml/modules")
_SBIN_PATH = "/usr/local/sbin:/usr/sbin:/sbin:/usr/local/bin:/usr/bin:/bin"
_SIZE_RE = re.compile(r"([1-9][0-9]*)([KMG])")
#: Seconds a process group is given to end after SIGTERM before SIGKILL.
_GRACE_S = 2.0


@dataclass(frozen=True)
class VcanOptions:
    """What ``hil vcan`` was asked for.

    Attributes
    ----------
    argv : tuple of str
        The command and its arguments.
    interfaces : int
        vcan0 .. vcan{interfaces-1}, 1..16.
    mem : str
        The user-mode kernel's memory (``2G``, ``512M``).
    timeout : float or None
        Wall-clock limit in seconds, boot included (None: none).
    method : str
        ``auto``, ``netns`` or ``uml``.
    kernel : str
        The user-mode kernel to boot (a path, or a name looked up on PATH and in the sbin
        folders).
    """

    argv: tuple[str, ...]
    interfaces: int = 2
    mem: str = "2G"
    timeout: float | None = None
    method: str = "auto"
    kernel: str = UML_BINARY

    def __post_init__(self) -> None:
        if not self.argv:
            raise ConfigError("no command given: hil vcan [OPTIONS] -- COMMAND [ARGS]")
        if not 1 <= self.interfaces <= 16:
            raise ConfigError(f"--interfaces (={self.interfaces}) must be in [1, 16]")
        parse_size(self.mem)
        if self.timeout is not None and not self.timeout > 0:
            raise ConfigError(f"--timeout (={self.timeout}) must be > 0 s")
        if self.method not in ("auto", "netns", "uml"):
            raise ConfigError(f"--via (={self.method!r}) must be auto, netns or uml")


def parse_size(text: str) -> int:
    """``512M``, ``2G`` -> bytes (ConfigError naming ``--mem`` otherwise; at least 256M)."""
    match = _SIZE_RE.fullmatch(text.strip().upper())
    if match is None:
        raise ConfigError(f"--mem {text!r}: expected a size such as 512M or 2G")
    size = int(match.group(1)) << {"K": 10, "M": 20, "G": 30}[match.group(2)]
    if size < 256 << 20:
        raise ConfigError(f"--mem {text!r}: the user-mode kernel needs at least 256M")
    return size


def host_has_vcan() -> tuple[bool, str]:
    """Whether this kernel can make vcan interfaces (SocketCAN and the vcan module), and why."""
    from hil.transport.bus import socketcan_support

    supported, why = socketcan_support()
    if not supported:
        return False, why
    if Path("/sys/module/vcan").exists():
        return True, "this kernel has SocketCAN and the vcan module is loaded"
    modprobe = shutil.which("modprobe", path=_SBIN_PATH)
    if os.geteuid() == 0 and modprobe is not None:
        done = subprocess.run([modprobe, "vcan"], capture_output=True, text=True, check=False)
        if done.returncode == 0:
            return True, "this kernel has SocketCAN; vcan loaded with modprobe"
        return False, f"this kernel has SocketCAN but modprobe vcan failed: {done.stderr.strip()}"
    return False, "this kernel has SocketCAN but the vcan module is not loaded"


def choose_method(method: str) -> tuple[str, str]:
    """``netns`` or ``uml`` for ``--via METHOD``, and why."""
    if method != "auto":
        return method, f"--via {method}"
    has_vcan, why = host_has_vcan()
    if has_vcan and os.geteuid() == 0:
        return "netns", f"{why}: a private network namespace"
    if has_vcan:
        return "uml", f"{why}, but a network namespace of its own needs root: user-mode kernel"
    return "uml", f"{why}: user-mode kernel"


def _missing(names: Sequence[str]) -> HilError:
    sudo = "" if os.geteuid() == 0 else "sudo "
    return HilError(
        f"{', '.join(names)} not found (a user-mode kernel with vcan needs it); install with: "
        f"{sudo}{INSTALL_HINT}"
    )


def uml_kernel(name: str = UML_BINARY) -> tuple[str, Path]:
    """The user-mode kernel's path and its CAN modules' folder (HilError naming what to install
    when the package, a module, kmod's ``insmod`` or iproute2's ``ip`` is missing)."""
    path = os.environ.get("PATH", "")
    kernel = shutil.which(name, path=f"{path}:{_SBIN_PATH}" if path else _SBIN_PATH)
    if kernel is None:
        raise _missing([name])
    done = subprocess.run([kernel, "--version"], capture_output=True, text=True, check=False)
    release = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    modules = _MODULES_ROOT / release / "kernel"
    absent = [m for m in MODULES if not (modules / m).is_file()]
    if not release or absent:
        raise _missing([f"{modules}/{m}" for m in absent] or [f"{UML_BINARY}'s modules"])
    tools = [t for t in ("insmod", "ip") if shutil.which(t, path=_SBIN_PATH) is None]
    if tools:
        raise _missing(tools)
    return kernel, modules


class _Group:
    """A child started in a process group of its own, stopped as a whole (SIGTERM, then
    SIGKILL after a grace time), and awaited until no process of the group is left."""

    def __init__(self, argv: Sequence[str], **popen: Any) -> None:
        self.process = subprocess.Popen(list(argv), start_new_session=True, **popen)
        self.pgid = self.process.pid

    def alive(self) -> bool:
        try:
            os.killpg(self.pgid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        # a group whose only members are zombies (waiting for their reaper) is over
        return any(_pgid_of_live(pid) == self.pgid for pid in _pids())

    def stop(self, first: int = signal.SIGTERM) -> None:
        for sig, grace in ((first, _GRACE_S), (signal.SIGKILL, 5.0)):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.pgid, sig)
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.process.wait(0.05)
                if self.process.returncode is not None and not self.alive():
                    return
        raise HilError(f"hil vcan: process group {self.pgid} did not end after SIGKILL")


def _pids() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def _pgid_of_live(pid: int) -> int | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] in ("Z", "X") else int(fields[2])


def _pump(source: int, sink: IO[bytes]) -> None:
    """Copy the pipe ``source`` to ``sink`` as it comes, until end of file."""
    with open(source, "rb", buffering=0) as pipe:
        while chunk := pipe.read(65536):
            with contextlib.suppress(BrokenPipeError, ValueError):
                sink.write(chunk)
                sink.flush()


def _wait(group: _Group, deadline: float | None) -> int | None:
    """The group leader's exit status, or None once ``deadline`` (monotonic) has passed."""
    while True:
        remaining = None if deadline is None else deadline - time.monotonic()
        if remaining is not None and remaining <= 0:
            return None
        try:
            return group.process.wait(None if remaining is None else min(remaining, 1.0))
        except subprocess.TimeoutExpired:
            continue


@contextlib.contextmanager
def _terminate_raises() -> Any:
    """SIGTERM raises KeyboardInterrupt meanwhile, as SIGINT does: both stop everything."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _supervise(group: _Group, options: VcanOptions, start: float, what: str) -> int | None:
    """Wait for ``group``; on timeout or Ctrl-C stop all of it. The leader's status, or the
    status ``hil vcan`` exits with when it stopped the group."""
    deadline = None if options.timeout is None else start + options.timeout
    try:
        with _terminate_raises():
            status = _wait(group, deadline)
    except KeyboardInterrupt:
        group.stop(signal.SIGINT if what == "netns" else signal.SIGTERM)
        print("hil vcan: interrupted; the command stopped", file=sys.stderr)
        return INTERRUPT_STATUS
    if status is None:
        group.stop(signal.SIGTERM)
        print(
            f"hil vcan: {shlex.join(options.argv)} ran past --timeout {options.timeout:g} s; "
            "stopped",
            file=sys.stderr,
        )
        return TIMEOUT_STATUS
    if group.alive():  # the leader is gone; what it left in its group goes too
        group.stop(signal.SIGKILL)
    return None


def run_in_netns(options: VcanOptions) -> int:
    """Run the command in a private network namespace with its own vcan interfaces (root, a
    host kernel with vcan)."""
    unshare = shutil.which("unshare", path=_SBIN_PATH)
    ip = shutil.which("ip", path=_SBIN_PATH)
    if unshare is None or ip is None:
        raise _missing([n for n, p in (("unshare", unshare), ("ip", ip)) if p is None])
    links = " && ".join(
        f"{ip} link add dev vcan{i} type vcan && {ip} link set dev vcan{i} mtu 72 "
        f"&& {ip} link set dev vcan{i} up"
        for i in range(options.interfaces)
    )
    mount = shutil.which("mount", path=_SBIN_PATH) or "mount"
    # a mount namespace of its own too, with sysfs mounted anew: /sys/class/net shows the
    # network namespace of whoever mounted it (as ip netns exec does)
    script = (
        f'{mount} -t sysfs sysfs /sys && {ip} link set dev lo up && {links} || exit 125; exec "$@"'
    )
    if (cannot := _cannot_run(options.argv[0])) is not None:
        return cannot
    start = time.monotonic()
    group = _Group(
        [unshare, "--net", "--mount", "--", "/bin/sh", "-c", script, "sh", *options.argv]
    )
    stopped = _supervise(group, options, start, "netns")
    if stopped is not None:
        return stopped
    code = int(group.process.returncode)
    return 128 - code if code < 0 else code


def _cannot_run(command: str) -> int | None:
    """127 (not found) or 126 (not executable), said on stderr as inside the user-mode kernel;
    None when ``command`` can be run."""
    found = shutil.which(command)
    if found is not None:
        return None
    if os.sep in command and Path(command).exists():
        err: OSError = PermissionError(13, "Permission denied")
        code = 126
    else:
        err, code = FileNotFoundError(2, "No such file or directory"), 127
    print(f"hil vcan: cannot run {command!r}: {err}", file=sys.stderr)
    return code


def _kernel_argv(kernel: str, tmp: Path, options: VcanOptions, out_w: int, err_w: int) -> list[str]:
    return [
        kernel,
        f"mem={options.mem.upper()}",
        "root=/dev/root",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        "quiet",
        f"init={tmp / 'init'}",
        "con=null",
        "con0=null,fd:1",  # the console (kernel messages, a failing init's traceback): the log
        "ssl=null",
        f"ssl1=fd:{out_w}",
        f"ssl2=fd:{err_w}",
    ]


def run_in_uml(options: VcanOptions) -> int:
    """Boot the user-mode kernel, run the command inside, carry out its exit status."""
    kernel, _modules = uml_kernel(options.kernel)
    with tempfile.TemporaryDirectory(prefix="hil-vcan-") as tmp_name:
        tmp = Path(tmp_name)
        status_path = tmp / "status.json"
        plan = {
            "argv": list(options.argv),
            "cwd": os.getcwd(),
            "env": _guest_environment(),
            "interfaces": options.interfaces,
            "insmod": shutil.which("insmod", path=_SBIN_PATH),
            "ip": shutil.which("ip", path=_SBIN_PATH),
            "status_path": str(status_path),
            "ttys": [_isatty(sys.stdout), _isatty(sys.stderr)],
        }
        (tmp / "plan.json").write_text(json.dumps(plan))
        init = tmp / "init"
        init.write_text(
            "#!/bin/sh\n"
            f"exec {shlex.quote(sys.executable)} -I {shlex.quote(str(_GUEST))} "
            f"{shlex.quote(str(tmp / 'plan.json'))}\n"
        )
        init.chmod(0o755)
        log_path = tmp / "kernel.log"
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        start = time.monotonic()
        try:
            with open(log_path, "wb") as log:
                group = _Group(
                    _kernel_argv(kernel, tmp, options, out_w, err_w),
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    pass_fds=(out_w, err_w),
                )
        finally:
            os.close(out_w)
            os.close(err_w)
        pumps = [
            threading.Thread(target=_pump, args=(fd, sink), daemon=True)
            for fd, sink in ((out_r, sys.stdout.buffer), (err_r, sys.stderr.buffer))
        ]
        for pump in pumps:
            pump.start()
        stopped = _supervise(group, options, start, "uml")
        for pump in pumps:
            pump.join(5.0)
        if stopped is not None:
            return stopped
        return _status(status_path, log_path)


def numba_cache_dir() -> Path:
    """Where numba's on-disk cache goes inside the user-mode kernel (unless the caller set
    ``NUMBA_CACHE_DIR``): ``$XDG_CACHE_HOME/hil/vcan-numba`` (default ``~/.cache``).

    hostfs shows file times to the second only, and numba keys its cache on the source file's
    time: the host's cache (``__pycache__``, times to the nanosecond) never matches inside, and a
    shared cache would be rewritten by each side in turn, each recompiling (45 s inside). A
    cache of the kernel's own, kept between runs, compiles once per machine.
    """
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hil" / "vcan-numba"


def _guest_environment() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", str(numba_cache_dir()))
    return env


def _isatty(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def _status(status_path: Path, log_path: Path) -> int:
    try:
        result = json.loads(status_path.read_text())
    except (OSError, ValueError):
        result = {"error": "the user-mode kernel ended without the command's exit status"}
    if "status" in result:
        return int(result["status"])
    tail = log_path.read_text(errors="replace").strip().splitlines()[-20:]
    raise HilError(
        f"{result['error']}; the kernel's last messages:\n" + "\n".join(f"  {t}" for t in tail)
    )


def register(subparsers: Any, name: str, help_text: str) -> None:
    """Add the ``vcan`` sub-command."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        name,
        help=help_text,
        description=f"{help_text}: its stdout, stderr and exit status come back as its own; "
        f"exit {TIMEOUT_STATUS} on --timeout, {INTERRUPT_STATUS} on Ctrl-C, 2 when a package is "
        f"missing ({INSTALL_HINT}). docs/bus.md has the details.",
        usage="hil vcan [--interfaces N] [--mem SIZE] [--timeout S] [--via M] [--kernel PATH] "
        "-- COMMAND [ARGS]",
    )
    parser.add_argument(
        "--interfaces", type=int, default=2, metavar="N", help="vcan0..vcanN-1 (default 2)"
    )
    parser.add_argument(
        "--mem", default="2G", metavar="SIZE", help="the user-mode kernel's memory (default 2G)"
    )
    parser.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help="stop everything after S seconds, boot included, and exit 124 (default: none)",
    )
    parser.add_argument(
        "--via",
        choices=("auto", "netns", "uml"),
        default="auto",
        help="netns: a network namespace of the host kernel (root, vcan module); uml: the "
        "user-mode kernel; auto (default): netns where it can, else uml",
    )
    parser.add_argument(
        "--kernel",
        default=UML_BINARY,
        metavar="PATH",
        help=f"the user-mode kernel to boot (default {UML_BINARY}, Debian's user-mode-linux)",
    )
    parser.add_argument("argv", nargs=argparse.REMAINDER, metavar="COMMAND [ARGS]")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the command with vcan interfaces; its exit status."""
    argv = list(args.argv)
    if argv and argv[0] == "--":
        argv = argv[1:]
    options = VcanOptions(
        tuple(argv), args.interfaces, args.mem, args.timeout, args.via, args.kernel
    )
    method, _why = choose_method(options.method)
    if method == "netns":
        return run_in_netns(options)
    return run_in_uml(options)
