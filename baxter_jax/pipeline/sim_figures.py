"""Figures and media of the simulated experiment: the study's Figs. 3, 10 and 13, and a GIF.

- `plot_torque_comparison`: simulated "measured" vs model torques of S0, E0, W0, W1 (Fig. 3).
- `plot_power_comparison`: instantaneous power per joint, measured vs model, of several runs (Fig. 13).
- `render_pose` / `render_snapshots` / `write_gif`: offscreen MuJoCo renders, one run solid and
  another as a translucent shadow (Fig. 10), and an animated GIF (Pillow) of both.
- `experiment_figures`: all of them for `simulation.experiment_stage`; `experiment_stage` runs the
  stage with them.

Rendering is headless OpenGL: EGL (Mesa works on CPU-only machines) unless MUJOCO_GL names another
MuJoCo backend (osmesa, glfw).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import mujoco
import numpy as np
from PIL import Image

from baxter_jax import params
from baxter_jax.physics import control, scene
from baxter_jax.physics.control import Rollout
from baxter_jax.pipeline.figures import DPI, JOINT_LABELS
from baxter_jax.studies.simulation import experiment_stage as _stage_without_figures

FIG3_JOINTS = ("s0", "e0", "w0", "w1")  # the joints of the study's Fig. 3
SHADOW_ALPHA = 0.3
# Free camera of the renders: looking at the middle of the hand's path, from the side the arm swings to.
CAMERA_LOOKAT_M = (0.1, -0.1, 0.1)
CAMERA_DISTANCE_M = 2.1
CAMERA_AZIMUTH_DEG = -20.0
CAMERA_ELEVATION_DEG = -25.0
HEADLIGHT_AMBIENT = (
    0.35,
    0.35,
    0.35,
)  # brighter than MuJoCo's default: the scene has one top light
HEADLIGHT_DIFFUSE = (0.6, 0.6, 0.6)
GIF_FRAME_S = 0.1  # one GIF frame per 0.1 s of motion, played in real time


def model_torques_Nm(r: Rollout, arm: params.ArmParams | None = None) -> np.ndarray:
    """The model's inverse-dynamics torques (N m) of the reference sent at each step, (N, 7)."""
    inverse = control.InverseDynamics(arm)
    return np.array(
        [inverse(q, qd, qdd) for q, qd, qdd in zip(r.q_ref_rad, r.qd_ref_rad_s, r.qdd_ref_rad_s2)][
            :-1
        ]
    )


def plot_torque_comparison(
    r: Rollout, path: str | os.PathLike[str], *, model_tau_Nm: np.ndarray | None = None
) -> dict[str, float]:
    """Fig. 3 analogue: applied (measured) vs model torques of S0, E0, W0, W1; RMS differences (N m)."""
    model_tau = model_torques_Nm(r) if model_tau_Nm is None else model_tau_Nm
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    rms = {}
    for ax, name in zip(axes.flat, FIG3_JOINTS):
        j = params.JOINT_NAMES.index(name)
        rms[name.upper()] = float(np.sqrt(np.mean((r.tau_Nm[:, j] - model_tau[:, j]) ** 2)))
        ax.plot(r.t_s, r.tau_Nm[:, j], lw=1.0, label="simulated measurement")
        ax.plot(r.t_s, model_tau[:, j], "--", lw=1.2, label="model (inverse dynamics)")
        ax.set_title(f"{JOINT_LABELS[j]}: RMS difference {rms[name.upper()]:.3f} N m")
        ax.set_ylabel("torque (N m)")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return rms


def plot_power_comparison(runs: Mapping[str, Rollout], path: str | os.PathLike[str]) -> Path:
    """Fig. 13 analogue: instantaneous power tau qd (W) per joint, measured (solid) vs model (dashed)."""
    fig, axes = plt.subplots(4, 2, figsize=(10, 10), sharex=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for (label, r), color in zip(runs.items(), colors):
        measured = r.tau_Nm * r.qd_rad_s[:-1]
        model = model_torques_Nm(r) * r.qd_ref_rad_s[:-1]
        for j, ax in enumerate(axes.flat[: params.N_JOINTS]):
            ax.plot(r.t_s, measured[:, j], color=color, lw=1.0, label=f"{label}, measured")
            ax.plot(r.t_s, model[:, j], "--", color=color, lw=1.0, label=f"{label}, model")
            ax.set_title(JOINT_LABELS[j])
            ax.set_ylabel("power (W)")
            ax.grid(alpha=0.3)
    axes.flat[-1].axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    axes.flat[-1].legend(handles, labels, loc="center")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return Path(path)


def _gl_context(width: int, height: int):
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend in ("glfw", "glx"):
        from mujoco.glfw import GLContext
    else:
        from mujoco.egl import GLContext
    return GLContext(width, height)


class PoseRenderer:
    """Offscreen renders of the scene: one state solid, optionally another as a translucent shadow."""

    def __init__(self, mj: mujoco.MjModel, width: int = 640, height: int = 480) -> None:
        mj.vis.global_.offwidth = max(mj.vis.global_.offwidth, width)
        mj.vis.global_.offheight = max(mj.vis.global_.offheight, height)
        mj.vis.headlight.ambient[:] = HEADLIGHT_AMBIENT
        mj.vis.headlight.diffuse[:] = HEADLIGHT_DIFFUSE
        self.model, self.width, self.height = mj, width, height
        self._ctx = _gl_context(width, height)
        self._ctx.make_current()
        self._scene = mujoco.MjvScene(mj, maxgeom=1000)
        self._context = mujoco.MjrContext(mj, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._camera = mujoco.MjvCamera()
        self._camera.lookat[:] = CAMERA_LOOKAT_M
        self._camera.distance = CAMERA_DISTANCE_M
        self._camera.azimuth = CAMERA_AZIMUTH_DEG
        self._camera.elevation = CAMERA_ELEVATION_DEG
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._data = mujoco.MjData(mj)
        self._shadow = mujoco.MjData(mj)

    def _pose(self, data: mujoco.MjData, q_rad: np.ndarray, object_qpos: np.ndarray | None) -> None:
        data.qpos[: params.N_JOINTS] = q_rad
        if object_qpos is not None:
            data.qpos[params.N_JOINTS :] = object_qpos
        mujoco.mj_kinematics(self.model, data)

    def render(
        self,
        q_rad: np.ndarray,
        object_qpos: np.ndarray | None = None,
        shadow_q_rad: np.ndarray | None = None,
        shadow_object_qpos: np.ndarray | None = None,
    ) -> np.ndarray:
        """RGB image (height, width, 3) uint8 of arm angles q_rad (7,), with an optional shadow arm."""
        self._ctx.make_current()
        self._pose(self._data, q_rad, object_qpos)
        mujoco.mjv_updateScene(
            self.model,
            self._data,
            self._option,
            self._perturb,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        if shadow_q_rad is not None:
            self._pose(self._shadow, shadow_q_rad, shadow_object_qpos)
            first = self._scene.ngeom
            mujoco.mjv_addGeoms(
                self.model,
                self._shadow,
                self._option,
                self._perturb,
                mujoco.mjtCatBit.mjCAT_DYNAMIC,
                self._scene,
            )
            for i in range(first, self._scene.ngeom):
                self._scene.geoms[i].rgba[3] = SHADOW_ALPHA
        viewport = mujoco.MjrRect(0, 0, self.width, self.height)
        mujoco.mjr_render(viewport, self._scene, self._context)
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, viewport, self._context)
        return np.flipud(rgb)

    def close(self) -> None:
        """Free the OpenGL context."""
        self._context.free()
        self._ctx.free()


def render_pose(
    mj: mujoco.MjModel, q_rad: np.ndarray, *, width: int = 320, height: int = 240
) -> np.ndarray:
    """One RGB render (height, width, 3) uint8 of the scene with the arm at q_rad (7,)."""
    renderer = PoseRenderer(mj, width, height)
    try:
        return renderer.render(q_rad)
    finally:
        renderer.close()


def _state(r: Rollout, t_s: float) -> tuple[np.ndarray, np.ndarray | None]:
    k = min(round(t_s / r.dt), r.q_rad.shape[0] - 1)
    return r.q_rad[k], None if r.object_qpos is None else r.object_qpos[k]


def render_snapshots(
    mj: mujoco.MjModel,
    solid: Rollout,
    shadow: Rollout | None,
    path: str | os.PathLike[str],
    *,
    times_s: Sequence[float] = params.STUDY_SNAPSHOT_TIMES_S,
    labels: tuple[str, str] = ("optimum", "nominal"),
) -> Path:
    """Fig. 10 analogue: frames at `times_s`, `solid` drawn solid and `shadow` (if any) translucent."""
    renderer = PoseRenderer(mj, 480, 360)
    try:
        frames = [
            renderer.render(*_state(solid, t), *(_state(shadow, t) if shadow else (None, None)))
            for t in times_s
        ]
    finally:
        renderer.close()
    fig, axes = plt.subplots(1, len(frames), figsize=(4 * len(frames), 3.4))
    for ax, frame, t in zip(np.atleast_1d(axes), frames, times_s):
        ax.imshow(frame)
        ax.set_title(f"t = {t:g} s")
        ax.axis("off")
    shadowed = f", {labels[1]} translucent" if shadow is not None else ""
    fig.suptitle(f"{labels[0]}{shadowed}; the target object in yellow")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return Path(path)


def write_gif(
    mj: mujoco.MjModel,
    solid: Rollout,
    shadow: Rollout | None,
    path: str | os.PathLike[str],
    *,
    frame_s: float = GIF_FRAME_S,
    width: int = 320,
    height: int = 240,
) -> Path:
    """Animated GIF of `solid` (and `shadow` translucent), one frame per `frame_s` of motion."""
    t_end = solid.t_s[-1] + solid.dt
    times = np.arange(0.0, t_end + 1e-9, frame_s)
    renderer = PoseRenderer(mj, width, height)
    try:
        frames = [
            Image.fromarray(
                renderer.render(*_state(solid, t), *(_state(shadow, t) if shadow else (None, None)))
            )
            for t in times
        ]
    finally:
        renderer.close()
    frames[0].save(
        path, save_all=True, append_images=frames[1:], duration=round(1e3 * frame_s), loop=0
    )
    return Path(path)


def experiment_figures(
    out_dir: Path, runs: Mapping[str, tuple[dict[str, Any], Rollout]], shown: str
) -> dict[str, str]:
    """Figs. 3, 13, 10 and the GIF of the experiment stage's runs; {caption: path relative to out_dir}."""
    nominal = runs["nominal"][1]
    optimum = runs[shown][1]
    figs: dict[str, str] = {}
    rms = plot_torque_comparison(nominal, out_dir / "sim_torques_nominal.png")
    rms_text = ", ".join(f"{j} {v:.3f}" for j, v in rms.items())
    figs[f"Simulated vs model torques on the nominal (Fig. 3 analogue; RMS N m: {rms_text})"] = (
        "sim_torques_nominal.png"
    )
    plot_power_comparison({"nominal": nominal, shown: optimum}, out_dir / "sim_power.png")
    figs[f"Instantaneous power, measured vs model, nominal vs {shown} (Fig. 13 analogue)"] = (
        "sim_power.png"
    )
    mj = scene.scene_model()
    render_snapshots(mj, optimum, nominal, out_dir / "sim_snapshots.png", labels=(shown, "nominal"))
    figs[f"{shown} solid, nominal translucent at t = 2, 5, 6, 7 s (Fig. 10 analogue)"] = (
        "sim_snapshots.png"
    )
    write_gif(mj, optimum, nominal, out_dir / "sim_motion.gif")
    figs[f"Both runs in motion ({shown} solid, nominal translucent)"] = "sim_motion.gif"
    return figs


def experiment_stage(out_dir: str | os.PathLike[str], sets=None, **kwargs) -> dict[str, Any]:
    """`simulation.experiment_stage` with these figures and media written into `out_dir`."""
    return _stage_without_figures(out_dir, sets, figures=experiment_figures, **kwargs)
