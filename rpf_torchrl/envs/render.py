"""Rendering of one row of :class:`~rpf_torchrl.envs.IntersectionEnv` with matplotlib (Agg), and GIF export."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

__all__ = ["render_scene", "save_gif"]

_EGO_COLOR = "#1f77b4"
_OTHER_COLOR = "#d62728"
_STOPPER_COLOR = "#ff7f0e"


def render_scene(env, index: int = 0, text: Optional[str] = None, width: int = 480, height: int = 480) -> np.ndarray:
    """Draw env row ``index`` (flat index) and return an RGB ``uint8`` array ``[height, width, 3]``.

    Roads are grey, crossing points black dots, stop lines white bars, the goal a green line,
    the ego a blue box and the other vehicles red boxes (orange: vehicles that will stop) with
    their slot number. ``text`` (e.g. the chosen action and c_v) is written in the top-left corner.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    c = env.config
    bf = env._buffers
    i = int(index)
    pos = bf["pos_BV"][i].detach().cpu().numpy()
    vel = bf["vel_BV"][i].detach().cpu().numpy()
    xl = bf["xl_BN"][i].detach().cpu().numpy()
    active = bf["active_BN"][i].detach().cpu().numpy()
    from_top = bf["from_top_BN"][i].detach().cpu().numpy()
    stop = bf["stop_BN"][i].detach().cpu().numpy()
    scenario = int(bf["scenario_B"][i])
    goal_x = -float(bf["goal_pos_B1"][i, 0])
    L, W, w = c.vehicle_length, c.vehicle_width, c.lane_width
    lanes = [0.0] if scenario == 0 else [-w / 2, w / 2]
    x_lo = -(c.ego_start_distance_max + w + 6.0)
    x_hi = goal_x + 8.0
    y_lo, y_hi = -c.road_after - 2.0, c.road_before + 2.0

    fig = Figure(figsize=(width / 100, height / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(y_lo, y_hi)
    ax.set_aspect("equal", adjustable="box")
    fig.patch.set_facecolor("#9ccc9c")
    ax.axis("off")
    # roads
    ax.add_patch(Rectangle((x_lo, -w / 2), x_hi - x_lo, w, color="#808080", zorder=1))
    road_x0 = min(lanes) - w / 2
    ax.add_patch(Rectangle((road_x0, y_lo), w * len(lanes), y_hi - y_lo, color="#808080", zorder=1))
    if len(lanes) == 2:
        ax.plot([0, 0], [y_lo, -w / 2], color="white", lw=1, ls="--", zorder=2)
        ax.plot([0, 0], [w / 2, y_hi], color="white", lw=1, ls="--", zorder=2)
    # stop lines (front bumper of a stopping vehicle halts before them) and crossing points
    for k, x in enumerate(lanes):
        top = scenario == 0 or k == 0
        y = w / 2 if top else -w / 2
        ax.plot([x - w / 2, x + w / 2], [y, y], color="white", lw=3, zorder=2)
        ax.plot([x], [0.0], "ko", ms=3, zorder=3)
    ax.plot([goal_x, goal_x], [-w / 2, w / 2], color="#00a000", lw=3, zorder=2)
    # vehicles
    x_e = -float(pos[0])
    ax.add_patch(Rectangle((x_e - L / 2, -W / 2), L, W, color=_EGO_COLOR, zorder=4))
    ax.text(x_e, W / 2 + 1.0, f"ego {vel[0]:.1f} m/s", ha="center", va="bottom", fontsize=7, zorder=6)
    for j in range(len(active)):
        if not active[j]:
            continue
        d = float(pos[1 + j])
        y = d if from_top[j] else -d
        color = _STOPPER_COLOR if stop[j] else _OTHER_COLOR
        ax.add_patch(Rectangle((float(xl[j]) - W / 2, y - L / 2), W, L, color=color, zorder=4))
        ax.text(float(xl[j]) + W / 2 + 0.8, y, f"{j + 1}", ha="left", va="center", fontsize=8, weight="bold", zorder=6)
    t = float(bf["sim_steps_B"][i]) * c.sim_dt
    header = f"t = {t:.2f} s   {'single' if scenario == 0 else 'bidirectional'}"
    if bool(bf["collision_B1"][i, 0]):
        header += "   COLLISION"
    elif bool(bf["goal_B1"][i, 0]):
        header += "   GOAL"
    if text:
        header += "\n" + text
    ax.text(x_lo + 1.0, y_hi - 1.0, header, ha="left", va="top", fontsize=8, zorder=7,
            bbox=dict(facecolor="white", alpha=0.8, lw=0))
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img


def save_gif(frames: Sequence[np.ndarray], path: str, fps: float = 4) -> str:
    """Write ``frames`` (RGB ``uint8`` arrays of equal shape) as an animated GIF at ``fps``; returns ``path``."""
    import imageio.v3 as iio

    if fps <= 0:
        raise ValueError(f"fps={fps} must be > 0")
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("save_gif needs at least one frame")
    iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    return str(path)
