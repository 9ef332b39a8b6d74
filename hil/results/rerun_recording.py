"""Rerun recordings of a run: each process logs what only it knows, in columns, off the hot loop.

One run is one rerun *recording* (one recording id, application ``can_hil_bench.<scenario>``);
each ``.rrd`` file of it in the run directory holds what one process knows (``emulator.rrd``,
``controller.rrd``; ``offline.rrd``, the offline run, from ``hil run`` itself, ``<variant>.rrd``
per variant of ``hil simulate``), so ``rerun RUN_DIR/*.rrd`` opens the whole run as one
recording. The controller writes its own; ``hil run`` writes the emulator's from its truth
records after the run (:func:`record_truth`), except where the emulator streams to a live viewer
(then it writes its file itself).

Timelines: ``sim_time`` (s since the first control cycle, a duration) and ``cycle`` (the control
cycle number). Entities (SI units; angles in rad, torques at the joint):

=================================== ============== ===========================================
entity                              written by     what
=================================== ============== ===========================================
``/mechanism``                      both           static: mirrors y, so that up is up in 2D
``/mechanism/frame``, ``/ground``   emulator       static: the fixed frame (or bar) and pivots
``/mechanism/links``                emulator       the links, line strips (m), every ~5 ms
``/mechanism/joints``               emulator       the moving joints, points (m)
``/mechanism/bucket``, ``/tip``     emulator       the excavator's bucket outline and tip
``/mechanism/tip_trail``            emulator       the tip's path over the last 0.5 s
``/mechanism/tip_path``             emulator       static: the tip's whole path
``/mechanism/reference_tip``        controller     a tip-path reference's target, and its path
``/joints/<j>/position_true``       emulator       true angle (rad)
``/joints/<j>/velocity_true``       emulator       true velocity (rad/s)
``/joints/<j>/position``            controller     measured (quantised) angle (rad)
``/joints/<j>/velocity_kf``, ``_fd`` controller    Kalman and finite-difference estimates
``/joints/<j>/reference``           controller     the law's reference (rad), if it has one
``/drives/<j>/torque_true``         emulator       joint torque the drive applies (N·m)
``/drives/<j>/current``             emulator       motor current (A)
``/drives/<j>/torque_cmd``, ``_meas`` controller   commanded and measured joint torque (N·m)
``/drives/<j>/statusword``          controller     CiA 402 statusword, and ``/state`` on change
``/timing/<figure>``                controller     sync_lateness_us, tpdo_latency_us, ...
``/bus/load_pct``                   emulator       modelled bus load of each cycle (%)
``/offline/...``                    ``hil run``    the offline run of the same variant
=================================== ============== ===========================================

Cost: the loop only appends to the arrays the processes keep anyway. The columns are sent with
``send_columns`` at the end (one call per entity), or, when a viewer is attached, every
``BATCH_INTERVAL_S`` by a :class:`BatchSender` thread with the rows collected since the last
batch. ``benchmarks/bench_recording.py`` measures both against logging entity by entity.
"""

from __future__ import annotations

import logging
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from drives.cia402 import state_from_statusword
from hil.core.config import Variant
from hil.core.errors import ProtocolError
from hil.results.drawing import bounds, drawing
from hil.results.references import LawReference
from hil.results.rundir import (
    TRUTH,
    load_json,
    load_records,
    recording_file,
    recording_id,  # here too: this module's API
    recording_name,
    sidecar_path,
)
from hil.transport.bus_load import cycle_load
from plant_emulator.build import initial_state
from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.plant import CoupledPlant

__all__ = [
    "BATCH_INTERVAL_S",
    "CLOSE_BATCH_ROWS",
    "CYCLE",
    "DRAW_PERIOD_S",
    "SIM_TIME",
    "TIMING",
    "BatchSender",
    "ControllerLog",
    "TruthLog",
    "application_id",
    "blueprint",
    "close_recording",
    "drive_names",
    "flush_recording",
    "open_for_process",
    "open_for_variant",
    "open_recording",
    "record_trace",
    "record_truth",
    "recording_id",
    "recording_name",
    "start_rerun",
    "viewer_listening",
    "write_emulator_recording",
]

log = logging.getLogger("hil.results.rerun_recording")

SIM_TIME = "sim_time"
#: the controller's per-cycle timing figures (µs)
TIMING = ("sync_lateness_us", "tpdo_latency_us", "compute_us", "rpdo_latency_us")
CYCLE = "cycle"
#: the mechanism is drawn every this much simulated time (s): smooth to the eye, cheap to send
DRAW_PERIOD_S = 0.005
#: rows a batch of :meth:`BatchSender.close` sends at most (20 s of a 1 kHz loop)
CLOSE_BATCH_ROWS = 20_000
#: length of the tip's trail (s)
TRAIL_S = 0.5
#: a live viewer gets the rows collected since the last batch this often (s)
BATCH_INTERVAL_S = 0.25

# colours: one per joint (or drive); the quantity is told by the line: the truth a thick
# translucent band, measurements and estimates thin lines on it, the reference white
_JOINT_COLOURS = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
)
_REF = (235, 235, 235)
_TIP = (255, 200, 0)


def _colour(k: int, alpha: int = 255) -> tuple[int, int, int, int]:
    return (*_JOINT_COLOURS[k % len(_JOINT_COLOURS)], alpha)


def application_id(scenario: str) -> str:
    """The rerun application id of a scenario's runs (the viewer keeps one layout per id).

    Letters, digits, ``_`` and ``-`` only (rerun renames other ids, with a warning).
    """
    return "can_hil_bench_" + re.sub(r"[^A-Za-z0-9_-]", "_", scenario)


def open_recording(
    path: Path | None,
    *,
    application: str,
    recording: str,
    name: str | None = None,
    blueprint: rrb.Blueprint | None = None,
    viewer_url: str | None = None,
) -> rr.RecordingStream:
    """A recording stream writing to ``path`` (``.rrd``) and, if given, to a viewer at
    ``viewer_url`` (``rerun+http://127.0.0.1:PORT/proxy``)."""
    rec = rr.RecordingStream(application, recording_id=recording)
    sinks: list[Any] = []
    if path is not None:
        sinks.append(rr.FileSink(str(path)))
    if viewer_url and viewer_listening(viewer_url):
        sinks.append(rr.GrpcSink(viewer_url))
    elif viewer_url:
        log.warning("no rerun viewer listens at %s: recording to the files only", viewer_url)
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    if name:
        rec.send_recording_name(name)
    return rec


def viewer_listening(url: str) -> bool:
    """Whether something accepts connections at the host and port of ``url``."""
    u = urllib.parse.urlparse(url)
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", u.port or 9876), timeout=0.5):
            return True
    except OSError:
        return False


def start_rerun(port: int, *args: str, timeout_s: float = 15.0) -> subprocess.Popen[bytes]:
    """Start ``python -m rerun ARGS`` listening on 127.0.0.1:``port`` only (``rr.spawn`` would
    listen on every interface) and wait until it accepts connections.

    It runs in a session of its own: ``python -m rerun`` is a wrapper that starts the viewer
    binary as its child, so stopping it takes ``os.killpg(proc.pid, signal.SIGTERM)``; a viewer
    meant to outlive the caller is simply left running.

    Raises
    ------
    HilError
        It exited, or did not listen within ``timeout_s``.
    """
    from hil.core.errors import HilError

    proc = subprocess.Popen(
        [sys.executable, "-m", "rerun", *args, "--port", str(port), "--bind", "127.0.0.1"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + timeout_s
    while not viewer_listening(f"rerun+http://127.0.0.1:{port}/proxy"):
        if proc.poll() is not None:
            raise HilError(f"rerun exited with {proc.returncode} before it listened on {port}")
        if time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGTERM)
            raise HilError(f"rerun did not listen on 127.0.0.1:{port} within {timeout_s:g} s")
        time.sleep(0.05)
    return proc


def flush_recording(rec: rr.RecordingStream, timeout_s: float = 30.0) -> None:
    """Flush what was sent to the sinks (a file sink: to its file), waiting at most
    ``timeout_s``; a viewer that went away is warned of, not waited for."""
    try:
        rec.flush(timeout_sec=timeout_s)
    except RuntimeError as err:
        log.warning("recording: %s", err)


def close_recording(rec: rr.RecordingStream, timeout_s: float = 2.0) -> None:
    """Flush everything to the sinks and close them (the ``.rrd`` gets its footer).

    A viewer that went away does not hold the process: the file sink has its data already,
    the viewer's part is dropped after ``timeout_s`` with a warning.
    """
    try:
        rec.flush(timeout_sec=timeout_s)
    except RuntimeError as err:  # rerun's error for a sink that cannot take the data
        log.warning("recording: %s (the .rrd file is complete)", err)
    finally:
        rec.disconnect()


def blueprint(
    mech: Mechanism,
    q0: FloatArray,
    drive_names: Sequence[str],
) -> rrb.Blueprint:
    """The layout the viewer opens on: the mechanism, joint angles, velocity estimates against
    the truth, torques (and currents, drive states), timing (and bus load)."""
    joints = mech.joint_names
    (x0, x1), (y0, y1) = bounds(mech, q0)

    def per_joint(*leaves: str, root: str = "joints", names: Sequence[str] = joints) -> list[str]:
        return [f"+ /{root}/{j}/{leaf}" for j in names for leaf in leaves]

    angles = per_joint("position", "position_true", "reference") + [
        f"+ /offline/joints/{j}/position" for j in joints
    ]
    velocity = per_joint("velocity_true", "velocity_kf", "velocity_fd")
    torques = per_joint(
        "torque_cmd", "torque_meas", "torque_true", root="drives", names=drive_names
    )
    currents = per_joint("current", root="drives", names=drive_names)
    status = per_joint("statusword", root="drives", names=drive_names)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(
                    name="Mechanism (m, y up)",
                    origin="/",
                    contents=["+ /mechanism/**"],
                    # the view's space is the mirrored one (y down): its y range is flipped
                    visual_bounds=rrb.VisualBounds2D(x_range=[x0, x1], y_range=[-y1, -y0]),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="Timing (µs)", contents=["+ /timing/**"]),
                    rrb.TimeSeriesView(name="Bus load (%)", contents=["+ /bus/**"]),
                    rrb.TextLogView(name="Drive states", contents=["+ /drives/**"]),
                    rrb.TimeSeriesView(name="Statusword", contents=status),
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="Joint angles (rad)", contents=angles),
                rrb.TimeSeriesView(name="Velocity: estimates vs truth (rad/s)", contents=velocity),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="Joint torques (N·m)", contents=torques),
                    rrb.TimeSeriesView(name="Motor currents (A)", contents=currents),
                ),
            ),
            column_shares=[2, 3],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
    )


# -- columns ---------------------------------------------------------------------------------------
def _indexes(cycles: FloatArray, period: float) -> list[rr.TimeColumn]:
    k = np.asarray(cycles, dtype=np.int64)
    return [
        rr.TimeColumn(SIM_TIME, duration=k * period),
        rr.TimeColumn(CYCLE, sequence=k),
    ]


def _series_style(
    rec: rr.RecordingStream, path: str, name: str, colour: Sequence[int], width: float = 1.5
) -> None:
    rec.log(path, rr.SeriesLines(names=name, colors=[colour], widths=width), static=True)


def _scalars(
    rec: rr.RecordingStream,
    path: str,
    cycles: FloatArray,
    period: float,
    v: FloatArray,
    indexes: list[rr.TimeColumn] | None = None,
) -> None:
    """One scalar per cycle; a NaN is "no value here" (a row left out), not a point.

    ``indexes``: ``_indexes(cycles, period)`` when the caller has it (built once per batch);
    rebuilt here only for the rows kept around NaNs.
    """
    v = np.asarray(v, dtype=float)
    keep = np.isfinite(v)
    if not keep.all():
        cycles, v, indexes = cycles[keep], v[keep], None
    if len(v):
        if indexes is None:
            indexes = _indexes(cycles, period)
        rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=v))


def _mirror(rec: rr.RecordingStream, prefix: str) -> None:
    """Rerun's 2D views have y down; the mechanism's frame has y up: mirror it once."""
    rec.log(f"{prefix}mechanism", rr.Transform3D(mat3x3=np.diag([1.0, -1.0, 1.0])), static=True)


class TruthLog:
    """What the emulator knows, sent in columns: true joint states, drive torques and currents,
    and the mechanism drawn every ``draw_period`` of simulated time.

    Rows are sent in order by :meth:`send` (any number per call: one batch, or the whole run);
    row ``i`` of all calls together is control cycle ``i`` (``sim_time = i·period``).

    Parameters
    ----------
    rec : rerun.RecordingStream
    mechanism : Mechanism
    drive_names : sequence of str
        Joint name of each drive, in drive order.
    servo : sequence of int
        Drives (indices) with a motor current state, in the order of the current columns.
    period : float
        Control period (s).
    q0 : ndarray, shape (n,), optional
        Initial configuration (rad): the fixed parts are drawn from it. Without it, nothing is
        drawn (the offline run beside a bus run).
    draw_period : float
        The mechanism is drawn every this much simulated time (s), on whole cycles.
    prefix : str
        Entity path prefix (``"offline/"`` for the offline run in a bus run's recording).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        mechanism: Mechanism,
        drive_names: Sequence[str],
        servo: Sequence[int],
        period: float,
        *,
        q0: FloatArray | None = None,
        draw_period: float = DRAW_PERIOD_S,
        prefix: str = "",
    ) -> None:
        self.rec = rec
        self.mech = mechanism
        self.drive_names = list(drive_names)
        self.servo = list(servo)
        self.period = period
        self.draw = q0 is not None
        self.draw_every = max(1, round(draw_period / period))
        self.prefix = prefix
        self.sent = 0
        self._trail_rows = max(2, math.ceil(TRAIL_S / (self.draw_every * period)))
        self._trail: list[FloatArray] = []
        self._path: list[FloatArray] = []
        p = prefix
        band = 4.0
        for k, j in enumerate(mechanism.joint_names):
            true = _colour(k, 90)
            _series_style(rec, f"{p}joints/{j}/position_true", f"{j} true", true, band)
            _series_style(rec, f"{p}joints/{j}/velocity_true", f"{j} true", true, band)
        for d in self.drive_names:
            c = mechanism.joint_names.index(d)
            _series_style(rec, f"{p}drives/{d}/torque_true", f"{d} true", _colour(c, 90), band)
            _series_style(rec, f"{p}drives/{d}/current", f"{d} current", _colour(c))
        _series_style(rec, f"{p}bus/load_pct", "modelled bus load", _colour(0))
        if q0 is not None:
            self._static(np.asarray(q0, dtype=float))

    def _static(self, q0: FloatArray) -> None:
        """The mirror of the 2D view, the frame and the fixed pivots."""
        p, rec = self.prefix, self.rec
        d = drawing(self.mech, q0)
        _mirror(rec, p)
        # styles, static: each frame then carries its geometry only
        for path, style in (
            ("links", rr.LineStrips2D.from_fields(colors=[_colour(0)], radii=0.008)),
            ("bucket", rr.LineStrips2D.from_fields(colors=[(188, 189, 34)], radii=0.006)),
            ("joints", rr.Points2D.from_fields(colors=[(240, 240, 240)], radii=0.012)),
            ("tip", rr.Points2D.from_fields(colors=[_TIP], radii=0.015)),
            ("tip_trail", rr.LineStrips2D.from_fields(colors=[_TIP], radii=0.003)),
        ):
            rec.log(f"{p}mechanism/{path}", style, static=True)
        if d.frame:
            self.rec.log(
                f"{p}mechanism/frame",
                rr.LineStrips2D(d.frame, colors=[(120, 120, 120)], radii=0.006),
                static=True,
            )
        if len(d.ground):
            self.rec.log(
                f"{p}mechanism/ground",
                rr.Points2D(d.ground, colors=[(200, 200, 200)], radii=0.015),
                static=True,
            )

    def send(
        self,
        q: FloatArray,
        qd: FloatArray,
        current: FloatArray | None = None,
        tau: FloatArray | None = None,
    ) -> None:
        """Send the next ``len(q)`` rows: ``q``, ``qd`` (m, n) rad, rad/s; ``current``
        (m, n_servo) A; ``tau`` (m, n_act) N·m."""
        q = np.asarray(q, dtype=float).reshape(-1, self.mech.n)
        m = len(q)
        if m == 0:
            return
        cycles = np.arange(self.sent, self.sent + m)
        p, rec, per = self.prefix, self.rec, self.period
        idx = _indexes(cycles, per)  # once per batch, for every entity without NaN rows
        qd = np.asarray(qd, dtype=float).reshape(m, -1)
        for j, name in enumerate(self.mech.joint_names):
            _scalars(rec, f"{p}joints/{name}/position_true", cycles, per, q[:, j], idx)
            _scalars(rec, f"{p}joints/{name}/velocity_true", cycles, per, qd[:, j], idx)
        if tau is not None and np.size(tau):
            tau = np.asarray(tau, dtype=float).reshape(m, -1)
            for k, d in enumerate(self.drive_names):
                _scalars(rec, f"{p}drives/{d}/torque_true", cycles, per, tau[:, k], idx)
        if current is not None and np.size(current):
            current = np.asarray(current, dtype=float).reshape(m, -1)
            for s, k in enumerate(self.servo):
                _scalars(
                    rec, f"{p}drives/{self.drive_names[k]}/current", cycles, per, current[:, s], idx
                )
        if self.draw:
            self._send_drawing(cycles, q)
        self.sent += m

    def _send_drawing(self, cycles: FloatArray, q: FloatArray) -> None:
        rows = np.nonzero(cycles % self.draw_every == 0)[0]
        if len(rows) == 0:
            return
        p, rec = self.prefix, self.rec
        draws = [drawing(self.mech, q[r]) for r in rows]
        idx = _indexes(cycles[rows], self.period)
        rec.send_columns(
            f"{p}mechanism/links",
            indexes=idx,
            columns=rr.LineStrips2D.columns(
                strips=_strips([s for d in draws for s in d.links])
            ).partition([len(d.links) for d in draws]),
        )
        rec.send_columns(
            f"{p}mechanism/joints",
            indexes=idx,
            columns=rr.Points2D.columns(positions=np.vstack([d.joints for d in draws])).partition(
                [len(d.joints) for d in draws]
            ),
        )
        if draws[0].tool:
            rec.send_columns(
                f"{p}mechanism/bucket",
                indexes=idx,
                columns=rr.LineStrips2D.columns(
                    strips=_strips([s for d in draws for s in d.tool])
                ).partition([len(d.tool) for d in draws]),
            )
        if draws[0].tip is not None:
            tips = np.array([d.tip for d in draws])
            trails = []
            for tip in tips:
                self._trail = [*self._trail[1 - self._trail_rows :], tip]
                trails.append(np.array(self._trail))
            self._path.append(tips)
            rec.send_columns(
                f"{p}mechanism/tip", indexes=idx, columns=rr.Points2D.columns(positions=tips)
            )
            rec.send_columns(
                f"{p}mechanism/tip_trail",
                indexes=idx,
                columns=rr.LineStrips2D.columns(strips=trails),
            )

    def send_bus_load(self, load_pct: FloatArray | Sequence[float]) -> None:
        """The modelled bus load of each cycle (%), from cycle 0."""
        v = np.asarray(load_pct, dtype=float)
        _scalars(self.rec, f"{self.prefix}bus/load_pct", np.arange(len(v)), self.period, v)

    def finish(self) -> None:
        """Static, after the last rows: the tip's whole path."""
        if self._path:
            self.rec.log(
                f"{self.prefix}mechanism/tip_path",
                rr.LineStrips2D([np.vstack(self._path)], colors=[_TIP], radii=0.002),
                static=True,
            )


def _strips(strips: list[FloatArray]) -> list[FloatArray] | FloatArray:
    """Line strips for ``LineStrips2D``: stacked into one array where all have one shape
    (rerun converts that in one piece; a list strip by strip: 150 ms of a 10 s gymnast run's
    2000 drawings, py-spy), else the list."""
    if strips and all(s.shape == strips[0].shape for s in strips):
        return np.stack(strips)
    return strips


class ControllerLog:
    """What the controller knows, sent in columns: measured positions, velocity estimates,
    references, commands, drive states and the per-cycle timing figures.

    Parameters
    ----------
    rec : rerun.RecordingStream
    joint_names, drive_names : sequence of str
        All coordinates; the joint of each drive, in drive order.
    period : float
        Control period (s).
    tip_path : ndarray, shape (p, 2), optional
        A tip-path reference's whole path (m), drawn once (``LawReference.tip_path``).
    prefix : str
        Entity path prefix.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        joint_names: Sequence[str],
        drive_names: Sequence[str],
        period: float,
        *,
        tip_path: FloatArray | None = None,
        prefix: str = "",
        draw_period: float = DRAW_PERIOD_S,
    ) -> None:
        self.rec = rec
        self.joint_names = list(joint_names)
        self.drive_names = list(drive_names)
        self.period = period
        self.prefix = prefix
        self.sent = 0
        self.draw_every = max(1, round(draw_period / period))
        self._state: list[int | None] = [None] * len(self.drive_names)
        p = prefix
        tag = "offline " if prefix else ""
        # the offline run beside a bus run: lighter lines
        a = 150 if prefix else 255
        for k, j in enumerate(self.joint_names):
            c = _colour(k, a)
            _series_style(rec, f"{p}joints/{j}/position", f"{j} {tag}measured", c)
            _series_style(rec, f"{p}joints/{j}/reference", f"{j} {tag}reference", _REF, 1.0)
            _series_style(rec, f"{p}joints/{j}/velocity_kf", f"{j} {tag}Kalman", c)
            _series_style(
                rec, f"{p}joints/{j}/velocity_fd", f"{j} {tag}finite diff.", _colour(k, 140), 0.8
            )
        for d in self.drive_names:
            i = self.joint_names.index(d)
            _series_style(rec, f"{p}drives/{d}/torque_cmd", f"{d} {tag}commanded", _colour(i, a))
            _series_style(
                rec, f"{p}drives/{d}/torque_meas", f"{d} {tag}measured", _colour(i, 140), 0.8
            )
            _series_style(rec, f"{p}drives/{d}/statusword", f"{d} statusword", _colour(i))
        for k, name in enumerate((*TIMING, "deadline_miss", "missing_frames")):
            _series_style(rec, f"{p}timing/{name}", name.replace("_", " "), _colour(k), 1.0)
        # the target tip is drawn in the bus run's own mechanism view only, never the offline one
        self._draw_tip = tip_path is not None and not prefix
        if self._draw_tip:
            _mirror(rec, p)
            rec.log(
                f"{p}mechanism/reference_path",
                rr.LineStrips2D([np.asarray(tip_path)], colors=[_REF], radii=0.002),
                static=True,
            )
            rec.log(
                f"{p}mechanism/reference_tip",
                rr.Points2D.from_fields(colors=[_REF], radii=0.012),
                static=True,
            )

    def send(
        self,
        position: FloatArray,
        velocity: FloatArray,
        velocity_fd: FloatArray,
        torque_cmd: FloatArray,
        torque_meas: FloatArray,
        *,
        statusword: FloatArray | None = None,
        timing: Mapping[str, FloatArray] | None = None,
        law: LawReference | None = None,
    ) -> None:
        """Send the next ``len(position)`` rows (one per control cycle).

        ``position`` (rad), ``velocity``, ``velocity_fd`` (rad/s): shape (m, n);
        ``torque_cmd``, ``torque_meas`` (N·m), ``statusword``: shape (m, n_act); ``timing``:
        name -> shape (m,) (µs, or counts for ``deadline_miss`` and ``missing_frames``);
        ``law``: what the law followed at these rows' cycles (its reference is drawn).
        """
        n = len(self.joint_names)
        position = np.asarray(position, dtype=float).reshape(-1, n)
        m = len(position)
        if m == 0:
            return
        cycles = np.arange(self.sent, self.sent + m)
        p, rec, per = self.prefix, self.rec, self.period
        idx = _indexes(cycles, per)  # once per batch, for every entity without NaN rows
        velocity = np.asarray(velocity, dtype=float).reshape(m, n)
        velocity_fd = np.asarray(velocity_fd, dtype=float).reshape(m, n)
        ref = None if law is None else law.series(n, position)
        for j, name in enumerate(self.joint_names):
            _scalars(rec, f"{p}joints/{name}/position", cycles, per, position[:, j], idx)
            _scalars(rec, f"{p}joints/{name}/velocity_kf", cycles, per, velocity[:, j], idx)
            _scalars(rec, f"{p}joints/{name}/velocity_fd", cycles, per, velocity_fd[:, j], idx)
            if ref is not None:
                _scalars(rec, f"{p}joints/{name}/reference", cycles, per, ref[:, j], idx)
        tc = np.asarray(torque_cmd, dtype=float).reshape(m, -1)
        tm = np.asarray(torque_meas, dtype=float).reshape(m, -1)
        for k, d in enumerate(self.drive_names):
            _scalars(rec, f"{p}drives/{d}/torque_cmd", cycles, per, tc[:, k], idx)
            _scalars(rec, f"{p}drives/{d}/torque_meas", cycles, per, tm[:, k], idx)
        if statusword is not None and np.size(statusword):
            sw = np.asarray(statusword, dtype=np.int64).reshape(m, -1)
            for k, d in enumerate(self.drive_names):
                _scalars(rec, f"{p}drives/{d}/statusword", cycles, per, sw[:, k].astype(float), idx)
                self._send_states(k, d, cycles, sw[:, k])
        for name, v in (timing or {}).items():
            _scalars(
                rec, f"{p}timing/{name}", cycles, per, np.asarray(v, dtype=float).reshape(m), idx
            )
        if self._draw_tip and law is not None and law.tip_pose is not None:
            rows = np.nonzero(cycles % self.draw_every == 0)[0]
            pose = law.tip_pose[rows]
            if len(rows):
                rec.send_columns(
                    f"{p}mechanism/reference_tip",
                    indexes=_indexes(cycles[rows], per),
                    columns=rr.Points2D.columns(positions=pose[:, :2]),
                )
        self.sent += m

    def _send_states(self, k: int, name: str, cycles: FloatArray, sw: FloatArray) -> None:
        """A text line each time drive ``k``'s CiA 402 state changes."""
        rows, texts = [], []
        prev = self._state[k]
        # a row whose word repeats the row before has that row's state: decode where it changes
        sw = np.asarray(sw)
        starts = [0, *(np.flatnonzero(sw[1:] != sw[:-1]) + 1).tolist()] if len(sw) else []
        for r in starts:
            word = int(sw[r])
            try:
                decoded = state_from_statusword(word)
                state, label = int(decoded), decoded.label
            except ProtocolError:
                state, label = -1, "no CiA 402 state"
            if state == prev:
                continue
            rows.append(r)
            texts.append(f"{name}: {label} (statusword 0x{word:04X})")
            prev = state
        self._state[k] = prev
        if rows:
            self.rec.send_columns(
                f"{self.prefix}drives/{name}/state",
                indexes=_indexes(cycles[rows], self.period),
                columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)),
            )


class BatchSender:
    """Send what a process collected since the last batch, every ``interval_s``, from a thread.

    ``send_new(max_rows)`` sends the rows collected since its last call, at most ``max_rows``
    of them (None: all), and says whether rows are left (the loggers keep count); it runs on
    this thread only, never on the loop's. :meth:`close` stops the thread and sends the rest, in
    batches of :data:`CLOSE_BATCH_ROWS` rows: the recording's sink writes each to its file
    before the next is built, so a long run's recording never sits in memory whole (a 600 s
    lockstep gymnast run's is 400 MB). Without a live viewer nothing needs to arrive early: then
    the thread is not started and everything is sent by :meth:`close`, after the loop.
    """

    def __init__(
        self, send_new: Callable[[int | None], bool], interval_s: float = BATCH_INTERVAL_S
    ) -> None:
        self.send_new = send_new
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="rerun-batches", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.send_new(None)
            except Exception as err:  # kept and re-raised by close(), on the caller's thread
                self.error = err
                return

    def close(self, flush: Callable[[], None] | None = None) -> None:
        """Stop the thread, then send what is left, batch by batch (``flush`` after each: the
        recording's own), re-raising an error of the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.error is not None:
            raise self.error
        while self.send_new(CLOSE_BATCH_ROWS):
            if flush is not None:
                flush()


# -- glue for the processes and the offline runs ---------------------------------------------------
def drive_names(mech: Mechanism) -> list[str]:
    """The joint name of each drive, in drive order."""
    return [mech.joint_names[j] for j in mech.actuated]


def open_for_variant(
    variant: Variant,
    scenario: str,
    mode: str,
    *,
    mechanism: Mechanism,
    q0: FloatArray,
    path: Path | None,
    recording: str,
    viewer_url: str | None = None,
) -> rr.RecordingStream:
    """:func:`open_recording` with the application id, name and blueprint of a scenario variant
    (``mechanism`` and its initial position ``q0``, rad, as the run built them)."""
    return open_recording(
        path,
        application=application_id(scenario),
        recording=recording,
        name=recording_name(scenario, variant.name, mode),
        blueprint=blueprint(mechanism, q0, drive_names(mechanism)),
        viewer_url=viewer_url,
    )


def open_for_process(
    args: Any, scenario: str, variant: Variant, mechanism: Mechanism, q0: FloatArray
) -> rr.RecordingStream:
    """The recording of one bus process (``hil emulate``/``hil control``) from its arguments:
    ``--rrd``, ``--recording-id`` (the run's, from ``hil run``; else its own), ``--viewer``."""
    rid = args.recording_id or recording_id(scenario, variant.name, args.mode)
    return open_for_variant(
        variant,
        scenario,
        args.mode,
        mechanism=mechanism,
        q0=q0,
        path=args.rrd,
        recording=rid,
        viewer_url=args.viewer,
    )


def record_truth(
    rec: rr.RecordingStream,
    truth: Mapping[str, FloatArray],
    *,
    plant: CoupledPlant,
    period: float,
    q0: FloatArray,
    bus_load_pct: FloatArray | Sequence[float] | None = None,
) -> None:
    """Log the emulator's part of a bus run from its truth records (``truth.npz``, or the rows
    it wrote as it went): what its own recording would hold, row for row (the true states,
    torques and currents of every row, the mechanism drawn from ``q0``, rad, on; the modelled
    bus load of each cycle from cycle 0 on, where given). Sent :data:`CLOSE_BATCH_ROWS` rows at
    a time, each flushed to the sink before the next is built, as the emulator's
    :class:`BatchSender` sends its last rows (a long run's recording never sits in memory whole).
    """
    mech = plant.mechanism
    sent = TruthLog(rec, mech, drive_names(mech), plant.servo, period, q0=q0)
    rows = len(truth["q"])
    for a in range(0, rows, CLOSE_BATCH_ROWS):
        if a:
            flush_recording(rec)
        b = min(rows, a + CLOSE_BATCH_ROWS)
        sent.send(truth["q"][a:b], truth["qd"][a:b], truth["current"][a:b], truth["tau"][a:b])
    if bus_load_pct is not None:
        sent.send_bus_load(bus_load_pct)
    sent.finish()


def write_emulator_recording(
    run_dir: Path, scenario: str, variant: Variant, plant: CoupledPlant, *, mode: str, rid: str
) -> str | None:
    """The emulator's part of a bus run's recording (``emulator.rrd``), written from what the
    emulator left in ``run_dir``: its truth records (``truth.npz``, else the rows it wrote as it
    went: a killed emulator's up to its last batch) and the bus load of each cycle it modelled
    (the truth's sidecar; left out where that is missing or does not read). ``hil run`` calls it
    after the run, ``hil report`` where the file is missing (a ``hil run`` killed before it got
    there). Nothing is written where the emulator left no truth row. Returns what failed, said
    (None: written, or nothing to write); never raises for the run's report."""
    truth, _ = load_records(run_dir / TRUTH)  # None where neither reads
    if truth is None or not len(truth.get("q", ())):
        return None
    period = variant.control.period_s
    bus_load = None
    wire: Any = load_json(sidecar_path(run_dir / TRUTH))
    try:  # the emulator's own account: every cycle from its first SYNC, from t = 0 on here
        loads = [
            cycle_load(int(frames), int(bits), bitrate=float(wire["bitrate"]), period=period)
            for frames, bits in zip(wire["frames"], wire["bits"], strict=True)
        ]
        bus_load = [c.load_pct for c in loads[max(0, len(loads) - int(wire["cycles"])) :]]
    except (TypeError, KeyError, ValueError, ZeroDivisionError):  # missing or malformed
        log.warning("%s: no bus load for the emulator's recording", sidecar_path(run_dir / TRUTH))
    q0 = initial_state(plant, variant.plant)[: plant.n]
    try:
        rec = open_for_variant(
            variant,
            scenario,
            mode,
            mechanism=plant.mechanism,
            q0=q0,
            path=run_dir / recording_file("emulator"),
            recording=rid,
        )
        try:
            record_truth(rec, truth, plant=plant, period=period, q0=q0, bus_load_pct=bus_load)
        finally:
            close_recording(rec)
    except Exception as err:  # a full disk, a truth of another plant: said, the report comes
        return f"emulator recording: {type(err).__name__}: {err}"
    return None


def record_trace(
    rec: rr.RecordingStream,
    variant: Variant,
    trace: Any,
    *,
    plant: CoupledPlant,
    law: LawReference | None = None,
    prefix: str = "",
    draw: bool = True,
) -> None:
    """Log an offline run's :class:`~hil.results.rundir.Trace`: its truth as the emulator
    would, its measurements, estimates and commands as the controller would (no drive states, no
    bus). ``plant``: the variant's plant, as the run built it; ``law``: what its law followed."""
    mech = plant.mechanism
    names = drive_names(mech)
    period = variant.control.period_s
    q0 = trace.q_true[0] if draw and len(trace.t) else None
    truth = TruthLog(rec, mech, names, plant.servo, period, q0=q0, prefix=prefix)
    truth.send(trace.q_true, trace.qd_true, trace.current)
    truth.finish()
    tip_path = law.tip_path if law is not None else None
    ctl = ControllerLog(rec, mech.joint_names, names, period, tip_path=tip_path, prefix=prefix)
    ctl.send(
        trace.q_meas,
        trace.v_kf,
        trace.v_fd,
        trace.tau_cmd,
        trace.tau_meas,
        timing={"compute_us": np.asarray(trace.compute_s) * 1e6},
        law=law,
    )
