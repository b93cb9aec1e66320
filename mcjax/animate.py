"""Animations of one closed-loop episode (``mcjax episode ... --animate FILE.gif|FILE.mp4``),
and the replay of an episode of a finished run from its recorded inputs (``--from DIR``).

Every frame is drawn by :func:`mcjax.plots.draw_scene`, the function behind the still
figure's road panel: one frame per step k = 0..K (the last: the final state), in real time
by default (one step of ``scenario.dt_s`` per frame). What the planner predicted at each
step is not in the trace; :func:`run_with_plans` records it by wrapping the planner object
the episode loop calls (the loop itself is unchanged).

Writing: GIF through matplotlib's Pillow writer, MP4 through imageio-ffmpeg (an ffmpeg binary
in a wheel) where it is installed. The file is written under a temporary name beside the
target and linked into place only when complete; an existing file is never replaced.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mcjax.config import Config, ConfigError
from mcjax.plots import EpisodePlans, draw_scene, new_figure

__all__ = ["animate_episode", "check_animation_target", "run_with_plans", "RecordedEpisode",
           "recorded_episode", "replay_mismatches", "FRAME_SIZE_IN", "MAX_FPS"]

SUFFIXES = (".gif", ".mp4")
FRAME_SIZE_IN = (10.0, 3.0)  # a frame's width and height [inch]; pixels = inches x dpi
MAX_FPS = 60.0
FFMPEG_HINT = "pip install imageio-ffmpeg"


# ----------------------------------------------------------------------------- planning


class _PlanRecorder:
    """A planner object that passes every call through and keeps each step's predictions:
    the EV's (``StepPlan.x_pred``) and, for a planner that exposes its last branch solution
    (IA-BMPC's ``last`` and ``last_modes``), every branch's path and mode probability."""

    def __init__(self, inner):
        self.inner = inner
        self.x_pred: list[np.ndarray] = []
        self.branch_x: list[np.ndarray] = []
        self.branch_p: list[np.ndarray] = []
        self.branch_boxes: list[np.ndarray] = []

    def reset(self) -> None:
        self.inner.reset()
        self.x_pred.clear()
        self.branch_x.clear()
        self.branch_p.clear()
        self.branch_boxes.clear()

    def plan(self, obs):
        step = self.inner.plan(obs)
        self.x_pred.append(np.array(step.x_pred, float))
        last, modes = getattr(self.inner, "last", None), getattr(self.inner, "last_modes", None)
        if getattr(last, "x", None) is not None and getattr(modes, "prob", None) is not None:
            self.branch_x.append(np.array(last.x, float))
            self.branch_p.append(np.asarray(modes.prob, float).reshape(-1))
            self.branch_boxes.append(np.array(last.boxes, float))
        return step

    def plans(self) -> EpisodePlans | None:
        """The episode's predictions (None if the planner's shapes vary between steps)."""
        try:
            x = np.stack(self.x_pred)
            bx = bp = bb = None
            if self.branch_x and len(self.branch_x) == len(self.x_pred):
                bx, bp = np.stack(self.branch_x), np.clip(np.stack(self.branch_p), 0.0, 1.0)
                bb = np.stack(self.branch_boxes)
        except ValueError:
            return None
        return EpisodePlans(x, bx, bp, bb)


def run_with_plans(cfg: Config, planner: str, traffic, trace: bool = True):
    """:func:`mcjax.episode.run_episode` with each step's predictions recorded: returns the
    :class:`mcjax.episode.EpisodeResult` and the :class:`mcjax.plots.EpisodePlans`."""
    from mcjax.episode import run_episode
    from mcjax.planners import build_planner

    rec = _PlanRecorder(build_planner(cfg, planner, np.asarray(traffic.sv_x).shape[1]))
    res = run_episode(cfg, planner, traffic, rec, trace=trace)
    return res, rec.plans()


# ----------------------------------------------------------------------------- writing


def check_animation_target(path: str | Path, opt: str = "--animate") -> Path:
    """Fail now, before any work: ``path`` must end in .gif or .mp4, must not exist (an
    animation never replaces a file), its folder must be writable, and an MP4 needs
    imageio-ffmpeg."""
    from mcjax.io import check_writable

    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise ConfigError(f"{opt} {str(p)!r}: must end in {' or '.join(SUFFIXES)}")
    if os.path.lexists(p):
        raise ConfigError(f"{opt} {str(p)!r}: exists; an animation never replaces a file "
                          "(remove it or choose another name)")
    if p.suffix.lower() == ".mp4":
        _ffmpeg(p, opt)
    check_writable(p, opt)
    return p


def _ffmpeg(p: Path, opt: str) -> str:
    """The ffmpeg binary of imageio-ffmpeg (a ConfigError saying how to get it)."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        raise ConfigError(f"{opt} {str(p)!r}: MP4 needs imageio-ffmpeg ({FFMPEG_HINT}); "
                          "a .gif needs nothing more") from None


def check_fps(fps: float | None) -> float | None:
    """``--fps``: a finite number in (0, MAX_FPS], or None (real time)."""
    if fps is None:
        return None
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= MAX_FPS):
        raise ConfigError(f"--fps {fps!r}: must be a number in (0, {MAX_FPS:g}] frames per "
                          "second")
    return float(fps)


def _gif_sink(fig, tmp: str, fps: float, dpi: int, target: Path):
    from matplotlib.animation import PillowWriter

    w = PillowWriter(fps=fps)
    w.setup(fig, tmp, dpi=dpi)
    return w.grab_frame, w.finish, lambda: None


def _mp4_sink(fig, tmp: str, fps: float, dpi: int, target: Path):
    """Raw RGB frames piped into imageio-ffmpeg's binary. Started by plain ``subprocess``
    (no Python runs in the child before exec: this process has imported JAX), in a process
    group of its own so that a Ctrl-C reaches only mcjax, which then ends it."""
    import subprocess

    from mcjax.io import OutputError

    exe = _ffmpeg(target, "--animate")
    fig.set_dpi(dpi)
    w, h = (int(round(v * dpi)) for v in fig.get_size_inches())
    # H.264's 4:2:0 frames come in 16-pixel blocks: pad (white) rather than rescale
    pw, ph = -(-w // 16) * 16, -(-h // 16) * 16
    log = tempfile.TemporaryFile()
    # -y: the temporary file mkstemp made for it, never the target
    proc = subprocess.Popen(
        [exe, "-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt",
         "rgb24", "-s", f"{pw}x{ph}", "-r", f"{fps:g}", "-i", "-", "-an", "-c:v", "libx264",
         "-pix_fmt", "yuv420p", "-f", "mp4", tmp],
        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log,
        process_group=0)  # not stopped by the terminal's Ctrl-C: this process stops it

    def grab():
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[:ph, :pw, :3]
        frame = np.full((ph, pw, 3), 255, np.uint8)
        frame[:rgb.shape[0], :rgb.shape[1]] = rgb
        proc.stdin.write(frame.tobytes())

    def finish():
        proc.stdin.close()
        if proc.wait() != 0:
            log.seek(0)
            why = log.read().decode(errors="replace").strip().splitlines()
            raise OutputError(f"--animate {str(target)!r}: ffmpeg failed (exit "
                              f"{proc.returncode}: {why[-1] if why else 'no message'}); "
                              "nothing written")
        log.close()

    def abort():
        proc.kill()
        proc.wait()
        log.close()

    return grab, finish, abort


def animate_episode(trace: pd.DataFrame, cfg: Config, path: str | Path, *, occupancy=None,
                    plans: EpisodePlans | None = None, title: str = "",
                    fps: float | None = None, dpi: int = 100, progress: bool = True) -> int:
    """Write the animation of one episode's trace to ``path`` (.gif or .mp4, which must not
    exist): one frame per trace row, at ``fps`` frames per second (default real time,
    1 / ``scenario.dt_s``). ``occupancy`` f[K, S, N+1, 2] and ``plans``: what the planner
    used and predicted at each step. A progress bar on stderr unless ``progress`` is False.
    Returns the number of frames written."""
    from tqdm import tqdm

    from mcjax.io import _UMASK, OutputError
    from mcjax.stop import check_stop

    target = check_animation_target(path)
    fps = check_fps(fps) or 1.0 / cfg.scenario.dt_s
    sc = cfg.scenario
    v_max = max(float(np.nanmax(trace["ev_v"].to_numpy(float))), 5.0)
    n_pred = plans.x_pred.shape[2] - 1 if plans is not None else sc.horizon
    # the camera follows the EV (a quarter from the left), wide enough for its prediction
    window = max(1.1 * n_pred * sc.dt_s * v_max, 40.0) / 0.75
    fig = new_figure(figsize=FRAME_SIZE_IN, dpi=dpi)
    ax = fig.add_subplot()
    fig.subplots_adjust(left=0.07, right=0.99, bottom=0.16, top=0.82)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=target.suffix)
    os.close(fd)
    n = len(trace)
    sink = _gif_sink if target.suffix.lower() == ".gif" else _mp4_sink
    abort = None
    try:
        grab, finish, abort = sink(fig, tmp, fps, dpi, target)
        # into a log (no terminal): an update every few seconds, not one a frame
        bar = tqdm(total=n, unit="frame", desc=f"animate {target.name}", file=sys.stderr,
                   disable=not progress, dynamic_ncols=True,
                   mininterval=0.1 if sys.stderr.isatty() else 5.0)
        try:
            for k in range(n):
                check_stop()  # Ctrl-C / SIGTERM of the command line: stop, leave nothing
                ax.clear()
                draw_scene(ax, trace, cfg, [k], occupancy=occupancy,
                           plan_step=k if k < n - 1 else None, plans=plans, window_m=window,
                           readout=True)
                ax.set_xlabel("x [m]")
                ax.set_title(title, fontsize=8, loc="right")
                grab()
                bar.update(1)
        finally:
            bar.close()
        finish()
        abort = None
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; the usual permissions
        _place(tmp, target)
    except FileExistsError:
        raise ConfigError(f"--animate {str(target)!r}: appeared while the animation was "
                          "drawn; left as it is (nothing written)") from None
    except OSError as e:  # a full disk, a folder gone: one line, nothing left behind
        raise OutputError(f"--animate {str(target)!r}: {e.strerror or e} while writing; "
                          "nothing written") from None
    finally:
        if abort is not None:  # stopped part way: the encoder goes too
            abort()
        if os.path.exists(tmp):
            os.unlink(tmp)
    return n


def _place(tmp: str, target: Path) -> None:
    """Give the finished temporary file the target's name, never replacing a file: a hard
    link fails if the name exists (however it came to); where a file system has no hard
    links, a rename after a last check."""
    try:
        os.link(tmp, target)
    except FileExistsError:
        raise
    except OSError:
        if os.path.lexists(target):
            raise FileExistsError(str(target)) from None
        os.rename(tmp, target)


# ----------------------------------------------------------------------------- replay


@dataclass(frozen=True)
class RecordedEpisode:
    """One episode of a finished run, ready to run again: its point's config, its traffic
    (as the run's workers got it) and the row the run recorded."""

    cfg: Config
    traffic: object
    row: dict
    label: str  # "sweep NAME, point P, episode E"
    provenance: str  # the run's mcjax version and commit


def recorded_episode(root: str | Path, point: int, planner: str, episode: int
                     ) -> RecordedEpisode:
    """The inputs of ``planner``'s ``episode`` at ``point`` of the run in ``root``
    (``mcjax run``): the point's config as the manifest records it (checked against its
    recorded hash), the sweep's modules imported, and the episode's traffic recomputed as
    the run's traffic phase computed it (docs/design.md §4.2, §4.6: the episode's key is
    fold_in(PRNGKey(seed), episode), every occupancy policy of the sweep's planners, in
    ``run.occupancy_dtype``)."""
    from mcjax.config import config_hash, from_dict
    from mcjax.io import OutputError, load, read_run_manifest
    from mcjax.planners import get_spec
    from mcjax.plugins import import_modules, resolve_plugins
    from mcjax.study import policies_of, task_traffic
    from mcjax.traffic.phase import traffic_batch

    label = str(root)
    m = read_run_manifest(root, f"--from {label!r}", "episodes are replayed from")
    sweep = m["sweep"]
    planners = list(sweep.get("planners", []))
    if planner not in planners:
        raise ConfigError(f"--planner {planner!r}: not a planner of the run {label!r} "
                          f"(its planners: {', '.join(planners)})")
    points = {int(p["point"]): p for p in m.get("points", [])}
    if point not in points:
        raise ConfigError(f"--point {point}: not a point of the run {label!r} (points "
                          f"0..{len(points) - 1})")
    n_ep = int(sweep.get("episodes", 0))
    if not 0 <= episode < n_ep:
        raise ConfigError(f"--episode {episode}: the run {label!r} has episodes 0..{n_ep - 1}")
    import_modules(tuple(sweep.get("modules") or ()))
    pt = points[point]
    cfg = from_dict(pt["config"])
    if config_hash(cfg) != pt.get("config_hash"):
        raise OutputError(f"--from {label!r}: point {point}'s config does not match its "
                          "recorded hash (the manifest was edited, or this mcjax reads "
                          "configs differently)")
    cfg = resolve_plugins(cfg, (planner,))
    df = load(root)
    sel = df[(df["point"] == point) & (df["planner"] == planner) & (df["episode"] == episode)]
    if sel.empty:
        raise OutputError(f"--from {label!r}: no row for {planner} episode {episode} (point "
                          f"{point}) yet (status {m.get('status', '?')})")
    row = sel.iloc[0].to_dict()
    if bool(row.get("failed")):
        raise ConfigError(f"--from {label!r}: {planner} episode {episode} (point {point}) did "
                          f"not run to its end ({str(row.get('error', ''))[:120]}); nothing "
                          "to replay")
    batch = traffic_batch(cfg, [episode], policies_of(planners), lean=True)
    traffic = task_traffic(batch, 0, get_spec(planner).occupancy)
    prov = f"mcjax {m.get('mcjax', '?')}, commit {str(m.get('git_commit') or '?')[:12]}"
    name = f"sweep {sweep.get('name', '?')}, point {point}, episode {episode}"
    return RecordedEpisode(cfg, traffic, row, name, prov)


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating, np.bool_)) and not isinstance(
        v, str)


def replay_mismatches(metrics: dict, row: dict, rel: float = 1e-9) -> list[str]:
    """The metrics of a replay that differ from the recorded row, as ``name = new
    (recorded old)``; wall times (``*_ms_*``) are not compared. Numbers agree to ``rel``
    (NaN equals NaN), everything else exactly."""
    out = []
    for k, v in metrics.items():
        if "_ms_" in k or k not in row:
            continue
        r = row[k]
        if _is_number(v) and _is_number(r):
            a, b = float(v), float(r)
            same = (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=rel,
                                                                      abs_tol=1e-12)
        else:
            same = str(v) == str(r)
        if not same:
            out.append(f"{k} = {v!r} (recorded {r!r})")
    return out
