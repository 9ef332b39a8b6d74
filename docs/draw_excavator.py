"""Draw docs/excavator_sketch.png from the model's polylines and print the design figures that
docs/excavator.md quotes.

Run from anywhere: ``python docs/draw_excavator.py`` (``--no-plot`` prints the figures only).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Arc, Rectangle

from hil.core.errors import SingularityError
from plant_emulator.mechanisms.excavator import (
    MOTOR_J,
    MOTOR_K_T,
    SIZING_PEAK_CURRENT,
    SIZING_RATED_CURRENT,
    Excavator,
)
from plant_emulator.mechanisms.excavator_kinematics import (
    POINT_NAMES,
    SINGULARITY_NAMES,
)

__all__ = ["draw", "figures"]

HERE = Path(__file__).resolve().parent
COLOURS = {
    "frame": "0.35", "link1": "tab:blue", "boom": "tab:orange", "link4": "tab:green",
    "link3": "tab:red", "link6": "tab:brown", "link7": "tab:purple", "bucket": "0.15",
}  # fmt: skip


def _grid(exc: Excavator, n: int) -> list[np.ndarray]:
    lo, hi = exc.tip_box[:, 0], exc.tip_box[:, 1]
    axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
    return [np.array([x, y, a]) for x in axes[0] for y in axes[1] for a in axes[2]]


def figures(exc: Excavator) -> None:
    """Print the numbers docs/excavator.md quotes (all computed from the model)."""
    d = exc.design
    q0 = exc.home
    print("home q (deg):", np.round(np.degrees(q0), 2))
    tp = exc.tip_pose(q0)
    print(f"home tip: x={tp[0]:.4f} m, y={tp[1]:.4f} m, psi={math.degrees(tp[2]):.2f} deg")
    print("home transmission angles (deg):",
          dict(zip(SINGULARITY_NAMES, np.round(np.degrees(exc.transmission_angles(q0)), 1),
                   strict=True)))  # fmt: skip
    print("home link angles theta1..theta7 (deg):", np.round(np.degrees(exc.link_angles(q0)), 1))
    print(
        "home velocity coefficients:",
        {k: round(float(v), 3) for k, v in exc.velocity_coefficients(q0).items()},
    )
    print("home M (kg m^2):\n", np.round(exc.mass_matrix(q0), 4))
    print("home gravity torques (N m):", np.round(exc.gravity(q0), 2))
    qs = [exc.inverse_tip(p) for p in _grid(exc, 9)]
    ta = np.degrees(np.array([exc.transmission_angles(q) for q in qs]))
    print("tip box:", np.round(exc.tip_box[:2], 3).tolist(),
          "psi", np.round(np.degrees(exc.tip_box[2]), 1).tolist())  # fmt: skip
    print("min transmission angle over the tip box (9^3 grid, deg):",
          dict(zip(SINGULARITY_NAMES, np.round(ta.min(axis=0), 1), strict=True)))  # fmt: skip
    qa = np.degrees(np.array(qs))
    print("joint ranges over the tip box (deg): min", np.round(qa.min(0), 1),
          "max", np.round(qa.max(0), 1))  # fmt: skip
    Md = np.array([np.diag(exc.mass_matrix(q)) for q in qs])
    G = np.array([exc.gravity(q) for q in qs])
    print("diag M over the box: min", np.round(Md.min(0), 3), "mean", np.round(Md.mean(0), 3),
          "max", np.round(Md.max(0), 3))  # fmt: skip
    print("sqrt(mean diag M / J_motor) (inertia-matched ratio):",
          np.round(np.sqrt(Md.mean(0) / MOTOR_J), 1))  # fmt: skip
    gpk = np.abs(G).max(0)
    n = np.array(exc.gear_ratios)
    print("peak |gravity torque| over the box (N m):", np.round(gpk, 2))
    print("gear ratios:", exc.gear_ratios)
    hold = n * MOTOR_K_T * SIZING_RATED_CURRENT
    peak = n * MOTOR_K_T * SIZING_PEAK_CURRENT
    print(f"N K_T i_rated ({SIZING_RATED_CURRENT} A):", np.round(hold, 1),
          "ratio to peak gravity:", np.round(hold / gpk, 1))  # fmt: skip
    print("holding current at the worst load (A):", np.round(gpk / (n * MOTOR_K_T), 2))
    print(f"N K_T i_peak ({SIZING_PEAK_CURRENT} A):", np.round(peak, 1))
    acc = (peak - gpk) / (Md.max(0) + n**2 * MOTOR_J)
    print("worst-case acceleration at peak current against gravity (rad/s^2):", np.round(acc))
    print("reflected rotor inertia N^2 J (kg m^2):", np.round(n**2 * MOTOR_J, 3))
    # single-joint ranges from home that stay in the workspace
    for j, name in enumerate(exc.joint_names):
        ends = []
        for sgn in (-1.0, 1.0):
            a = 0.0
            while a < math.pi:
                q = q0.copy()
                q[j] += sgn * (a + math.radians(0.25))
                if not exc.in_workspace(q):
                    break
                a += math.radians(0.25)
            ends.append(sgn * math.degrees(a))
        print(f"single-joint range of {name} from home (deg): [{ends[0]:+.1f}, {ends[1]:+.1f}]")
    print("masses (kg):", d.m, " inertias (kg m^2):", np.round(exc.body_inertia[:, 1], 4))


def _label(ax: Axes, a: np.ndarray, b: np.ndarray, text: str, side: float = 1.0,
           off: float = 0.035, colour: str = "k", at: float = 0.5) -> None:  # fmt: skip
    m = a + at * (b - a)
    t = b - a
    nrm = np.array([-t[1], t[0]]) / max(np.hypot(*t), 1e-12)
    p = m + side * off * nrm
    ax.annotate(
        text,
        p,
        ha="center",
        va="center",
        fontsize=8,
        color=colour,
        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8},
    )


def _draw_mech(ax: Axes, exc: Excavator, q: np.ndarray, *, ghost: bool = False) -> None:
    lines = exc.polylines(q)
    keys = list(COLOURS)
    for key, line in zip(keys, lines, strict=True):
        if ghost:
            ax.plot(line[:, 0], line[:, 1], "-", color="0.75", lw=0.8, zorder=1)
        else:
            lw = 5 if key == "frame" else 2.5
            ax.plot(line[:, 0], line[:, 1], "-", color=COLOURS[key], lw=lw,
                    solid_capstyle="round", zorder=3)  # fmt: skip
            if key == "bucket":
                ax.fill(line[:, 0], line[:, 1], color="0.8", zorder=2)


def draw(exc: Excavator, path: Path) -> None:
    """Save the dimensioned sketch at the home pose and the workspace panel to ``path``."""
    lk = exc.linkage
    q0 = exc.home
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(15, 7.4), gridspec_kw={"width_ratios": [1.1, 1]})

    # -- left: home pose with dimensions ---------------------------------------------------
    _draw_mech(ax, exc, q0)
    pts = dict(zip(POINT_NAMES, exc.joints(q0), strict=True))
    ax.plot(*np.array([pts[k] for k in POINT_NAMES if k not in ("T",)]).T, "o", ms=5, mfc="white",
            mec="k", zorder=4)  # fmt: skip
    offsets = {
        "O1": (-0.09, 0.0), "O4": (-0.09, 0.0), "O6": (-0.09, 0.0), "B": (-0.05, -0.03),
        "C": (0.0, 0.045), "P": (-0.035, 0.035), "D": (-0.05, -0.01), "E": (0.035, 0.03),
        "F": (0.04, 0.01), "T": (0.0, -0.045),
    }  # fmt: skip
    for k, (dx, dy) in offsets.items():
        ax.annotate(k, pts[k] + np.array([dx, dy]), ha="center", va="center", fontsize=10,
                    fontweight="bold")  # fmt: skip
    for k in ("O1", "O4", "O6"):
        x, y = pts[k]
        ax.annotate(f"({x:.2f}, {y:.2f})", pts[k] + np.array([-0.1, -0.035]), ha="center",
                    fontsize=7, color="0.3")  # fmt: skip
    dims = [
        ("O1", "B", f"l1 = {lk.l1:.2f}", 1, "link1", 0.5),
        ("B", "C", f"l2 = {lk.l2:.2f}", -1, "boom", 0.25),
        ("C", "D", f"l5 = {lk.l5:.2f}", 1, "boom", 0.72),
        ("O4", "P", f"l4 = {lk.l4:.2f}", -1, "link4", 0.5),
        ("P", "C", f"l3 = {lk.l3:.2f}", 1, "link3", 0.5),
        ("O6", "E", f"l6 = {lk.l6:.2f}", -1, "link6", 0.6),
        ("E", "F", f"l7 = {lk.l7:.2f}", 1, "link7", 0.3),
        ("D", "F", f"l8 = {lk.l8:.2f}", 1, "bucket", 0.5),
        ("D", "T", f"tip = {lk.tip:.2f}", -1, "bucket", 0.5),
    ]
    for a, b, text, side, key, at in dims:
        _label(ax, pts[a], pts[b], text, side=side, off=0.05, colour=COLOURS[key], at=at)
    # the bend φ at C between link 2 (extended) and link 5
    th = exc.link_angles(q0)
    c = pts["C"]
    r = 0.09
    ax.plot(*np.array([c, c + 1.4 * r * np.array([math.cos(th[1]), math.sin(th[1])])]).T, ":",
            color="0.4", lw=1)  # fmt: skip
    ax.add_patch(Arc(c, 2 * r, 2 * r, theta1=math.degrees(th[1] - lk.phi),
                     theta2=math.degrees(th[1]), color="0.2", lw=1))  # fmt: skip
    mid = th[1] - lk.phi / 2
    ax.annotate(f"φ = {math.degrees(lk.phi):.0f}°", c + 1.55 * r * np.array([math.cos(mid),
                math.sin(mid)]), fontsize=9, ha="center")  # fmt: skip
    # β at D between the bucket axis D→T and the lug D→F
    dpt = pts["D"]
    rb = 0.06
    ax.add_patch(Arc(dpt, 2 * rb, 2 * rb, theta1=math.degrees(th[6]),
                     theta2=math.degrees(th[6] + lk.beta), color="0.2", lw=1))  # fmt: skip
    mid = th[6] + lk.beta / 2
    ax.annotate(f"β = {math.degrees(lk.beta):.0f}°", dpt + 1.9 * rb * np.array([math.cos(mid),
                math.sin(mid)]), fontsize=9, ha="center")  # fmt: skip
    # driven angles: arcs from +x, named at the arc; values in a text box
    for k, ang, name in (("O1", q0[0], "θ1"), ("O4", q0[1], "θ4"), ("O6", q0[2], "θ5")):
        o = pts[k]
        ra = 0.05
        ax.plot(*np.array([o, o + np.array([1.6 * ra, 0])]).T, ":", color="0.4", lw=1)
        ax.add_patch(Arc(o, 2 * ra, 2 * ra, theta1=min(0.0, math.degrees(ang)),
                         theta2=max(0.0, math.degrees(ang)), color="0.2", lw=1))  # fmt: skip
        mid = 0.5 * ang
        ax.annotate(name, o + 1.55 * ra * np.array([math.cos(mid), math.sin(mid)]), fontsize=8,
                    ha="center", va="center")  # fmt: skip
    m_txt = ", ".join(f"{v:.1f}" for v in exc.design.m)
    ax.text(
        -0.43, -0.6,
        f"home: θ1 = {math.degrees(q0[0]):.0f}°, θ4 = {math.degrees(q0[1]):.0f}°, "
        f"θ5 = {math.degrees(q0[2]):.0f}° (absolute, CCW from +x)\n"
        f"masses links 1..7, bucket (kg): {m_txt}\n"
        f"gear ratios θ1, θ4, θ5: {', '.join(f'{n:g}' for n in exc.gear_ratios)}",
        fontsize=8, va="bottom", ha="left",
        bbox={"boxstyle": "round,pad=0.3", "fc": "white", "ec": "0.7"},
    )  # fmt: skip
    box = exc.tip_box
    ax.add_patch(Rectangle((box[0, 0], box[1, 0]), box[0, 1] - box[0, 0], box[1, 1] - box[1, 0],
                           fill=False, ls="--", ec="tab:cyan", lw=1.2))  # fmt: skip
    ax.annotate("digging box", (box[0, 1], box[1, 0] - 0.03), ha="right", fontsize=8,
                color="tab:cyan")  # fmt: skip
    ax.axhline(box[1, 1], color="peru", lw=1, ls="-", alpha=0.6)
    ax.annotate("soil surface", (-0.35, box[1, 1] + 0.01), fontsize=8, color="peru")
    ax.set_title(
        "Excavator prototype at home: lengths in m (paper 000, Fig. 2 numbering)", fontsize=11
    )
    ax.set_aspect("equal")
    ax.set_xlim(-0.45, 1.05)
    ax.set_ylim(-0.62, 0.68)
    ax.grid(alpha=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m), gravity −y")

    # -- right: workspace ----------------------------------------------------------------------
    xs = np.linspace(-0.35, 1.35, 137)
    ys = np.linspace(-1.0, 0.7, 137)
    wm = math.degrees(exc.design.workspace_margin)
    handles = []
    for psi, col in ((box[2, 0], "tab:blue"), (-math.pi / 2, "tab:green"), (box[2, 1], "tab:red")):
        img = np.full((ys.size, xs.size), -90.0)
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                try:
                    q = exc.inverse_tip(np.array([x, y, psi]))
                    img[j, i] = math.degrees(float(exc.transmission_angles(q).min()))
                except SingularityError:
                    pass
        ax2.contourf(xs, ys, img, levels=[wm, 90.0], colors=[col], alpha=0.15)
        ax2.contour(xs, ys, img, levels=[wm], colors=[col], linewidths=1.2)
        handles.append(Rectangle((0, 0), 1, 1, fc=col, alpha=0.3, ec=col,
                                 label=f"bucket angle ψ = {math.degrees(psi):.0f}°"))  # fmt: skip
    lo, hi = box[:, 0], box[:, 1]
    for x in (lo[0], hi[0]):
        for y in (lo[1], hi[1]):
            _draw_mech(ax2, exc, exc.inverse_tip(np.array([x, y, -math.pi / 2])), ghost=True)
    _draw_mech(ax2, exc, q0)
    ax2.add_patch(Rectangle((box[0, 0], box[1, 0]), box[0, 1] - box[0, 0], box[1, 1] - box[1, 0],
                            fill=False, ls="--", ec="tab:cyan", lw=1.5))  # fmt: skip
    handles.append(Rectangle((0, 0), 1, 1, fill=False, ls="--", ec="tab:cyan",
                             label="digging box (tip_box)"))  # fmt: skip
    ax2.legend(handles=handles, loc="upper right", fontsize=8)
    ax2.set_title(
        f"Workspace: tip positions with all five transmission angles ≥ {wm:.0f}°,\n"
        f"per bucket angle (grey: the box corners at ψ = −90°)",
        fontsize=10,
    )
    ax2.set_aspect("equal")
    ax2.set_xlim(-0.35, 1.35)
    ax2.set_ylim(-1.0, 0.7)
    ax2.grid(alpha=0.3)
    ax2.set_xlabel("x (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--no-plot", action="store_true", help="print the figures only")
    parser.add_argument("--out", type=Path, default=HERE / "excavator_sketch.png")
    args = parser.parse_args()
    exc = Excavator()
    figures(exc)
    if not args.no_plot:
        draw(exc, args.out)
        print("wrote", args.out)


if __name__ == "__main__":
    main()
