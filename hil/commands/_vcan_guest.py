"""Process 1 of the user-mode kernel that ``hil vcan`` boots (run as a script, standard library
only: it runs before anything is set up, as the kernel's ``init``).

It reads the plan ``hil vcan`` wrote (JSON: the command, its working directory and environment,
the number of vcan interfaces, the paths of ``insmod`` and ``ip``, where to write the exit
status), then:

1. mounts ``/proc``, ``/sys``, ``/dev`` (devtmpfs), ``/dev/pts`` and ``/dev/shm`` (these mounts
   are the guest kernel's own; the host's file system, seen through hostfs, is not changed);
2. loads ``can``, ``can-raw``, ``can-bcm``, ``can-dev`` and ``vcan`` from the user-mode kernel's
   modules (``insmod``), brings ``lo`` up and creates ``vcan0 .. vcanN-1`` (mtu 72: CAN FD), up;
3. runs the command with stdin ``/dev/null``, stdout on the serial line ``/dev/ttyS1`` and
   stderr on ``/dev/ttyS2`` (raw mode: bytes pass unchanged), which the host side connected to
   two pipes of its own, so nothing of the kernel's console mixes in;
4. reaps every orphan meanwhile (it is process 1), waits for the serial lines to drain, writes
   ``{"status": N}`` (or ``{"error": ...}`` when the set-up failed) to the status file, syncs and
   powers the kernel off. The kernel's own exit status says nothing about the command's.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
import termios
import threading
import tty
from pathlib import Path
from typing import Any

#: The modules, in load order (each after those it depends on), below ``kernel/``.
MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "net/can/can-bcm.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
)
#: Where Debian's user-mode-linux package puts them (``dpkg -L user-mode-linux``).
MODULES_ROOT = Path("/usr/lib/uml/modules")
#: The serial lines the command's stdout and stderr go to (``ssl1``, ``ssl2`` on the host).
STDOUT_LINE = "/dev/ttyS1"
STDERR_LINE = "/dev/ttyS2"
#: The CAN FD MTU of a vcan interface (``struct canfd_frame``).
CANFD_MTU = 72

_MS_NOSUID, _MS_NODEV, _MS_NOEXEC = 2, 4, 8
_RB_POWER_OFF = 0x4321FEDC

_libc = ctypes.CDLL(None, use_errno=True)


def _mount(source: str, target: str, fstype: str, flags: int = 0, data: str = "") -> None:
    if os.path.ismount(target):  # the kernel mounts devtmpfs on /dev itself
        return
    Path(target).mkdir(parents=True, exist_ok=True)
    if _libc.mount(source.encode(), target.encode(), fstype.encode(), flags, data.encode()) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"mount -t {fstype} {source} {target}: {os.strerror(err)}")


def _run(argv: list[str]) -> None:
    done = subprocess.run(argv, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: exit {done.returncode}: {done.stderr.strip()}")


def set_up(plan: dict[str, Any]) -> None:
    """Mount the kernel file systems, load the CAN modules, create the vcan interfaces."""
    _mount("proc", "/proc", "proc", _MS_NOSUID | _MS_NODEV | _MS_NOEXEC)
    _mount("sys", "/sys", "sysfs", _MS_NOSUID | _MS_NODEV | _MS_NOEXEC)
    _mount("dev", "/dev", "devtmpfs", _MS_NOSUID, "mode=0755")
    _mount("devpts", "/dev/pts", "devpts", _MS_NOSUID | _MS_NOEXEC, "mode=0620,ptmxmode=0666")
    _mount("shm", "/dev/shm", "tmpfs", _MS_NOSUID | _MS_NODEV, "mode=1777")
    modules = MODULES_ROOT / os.uname().release / "kernel"
    for module in MODULES:
        _run([plan["insmod"], str(modules / module)])
    commands = ["link set dev lo up"]
    for i in range(int(plan["interfaces"])):
        name = f"vcan{i}"
        commands += [
            f"link add dev {name} type vcan",
            f"link set dev {name} mtu {CANFD_MTU}",
            f"link set dev {name} up",
        ]
    # one ip process for all of it: a process start costs 0.1 s in the user-mode kernel
    done = subprocess.run(
        [plan["ip"], "-batch", "-"],
        input="\n".join(commands) + "\n",
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        raise RuntimeError(f"ip -batch: exit {done.returncode}: {done.stderr.strip()}")


def _open_line(path: str) -> int:
    fd = os.open(path, os.O_WRONLY | os.O_NOCTTY)
    tty.setraw(fd)
    return fd


def _copy(source: int, line: int) -> None:
    with open(source, "rb", buffering=0) as pipe:
        while chunk := pipe.read(65536):
            view = memoryview(chunk)
            while view:
                view = view[os.write(line, view) :]


def _stream(line: int, host_is_tty: bool) -> tuple[int, threading.Thread | None]:
    """The fd the command writes to for one serial line: the line itself where the host's
    stream is a terminal too, else a pipe copied to the line (so that the command's
    ``isatty()`` says what it would say on the host)."""
    if host_is_tty:
        return line, None
    read_end, write_end = os.pipe()
    copier = threading.Thread(target=_copy, args=(read_end, line), daemon=True)
    copier.start()
    return write_end, copier


def run_command(plan: dict[str, Any], out_line: int, err_line: int) -> int:
    """Run the plan's command; its exit status (128 + N when killed by signal N, 127 when it
    cannot be started), every orphan reaped meanwhile."""
    out_tty, err_tty = plan["ttys"]
    out_fd, out_copier = _stream(out_line, out_tty)
    err_fd, err_copier = _stream(err_line, err_tty)
    try:
        child = subprocess.Popen(
            plan["argv"],
            stdin=subprocess.DEVNULL,
            stdout=out_fd,
            stderr=err_fd,
            cwd=plan["cwd"],
            env=plan["env"],
        )
    except OSError as err:
        os.write(err_line, f"hil vcan: cannot run {plan['argv'][0]!r}: {err}\n".encode())
        code = 126 if isinstance(err, PermissionError) else 127
    else:
        while True:  # process 1 reaps the orphans too; the command's own status ends the loop
            pid, wait_status = os.wait()
            if pid == child.pid:
                code = os.waitstatus_to_exitcode(wait_status)
                code = 128 - code if code < 0 else code
                break
    for fd, copier in ((out_fd, out_copier), (err_fd, err_copier)):
        if copier is not None:
            os.close(fd)
            copier.join(2.0)  # an orphan that still holds the pipe open is not waited for
    return code


def _write_status(path: str, result: dict[str, Any]) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, json.dumps(result).encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def main(plan_path: str) -> None:
    """Set up, run, report, power off (never returns)."""
    plan = json.loads(Path(plan_path).read_text())
    result: dict[str, Any]
    out_fd = err_fd = -1
    try:
        try:
            set_up(plan)
            out_fd = _open_line(STDOUT_LINE)
            err_fd = _open_line(STDERR_LINE)
        except (OSError, RuntimeError, termios.error) as err:
            result = {"error": f"setting up the user-mode kernel failed: {err}"}
        else:
            result = {"status": run_command(plan, out_fd, err_fd)}
        for fd in (out_fd, err_fd):
            if fd >= 0:
                termios.tcdrain(fd)
        _write_status(plan["status_path"], result)
    finally:
        os.sync()
        _libc.reboot(_RB_POWER_OFF)
        os._exit(1)  # reboot() failed: the host side sees no status and says so


if __name__ == "__main__":
    main(sys.argv[1])
