"""Sensor realism: configuration of camera and IMU effects, named presets, sweep variants.

Every effect is a *knob*: a small frozen dataclass whose presence switches it on (``None``
is off, the default). :class:`CameraEffects` and :class:`ImuEffects` group the knobs;
:class:`cgsim.sim.world.WorldConfig` carries them (``camera_effects``, ``imu_effects``)
or a preset name (``preset``); the models live in :mod:`cgsim.sim.camera_effects` and
:mod:`cgsim.sim.imu_effects`. Ground truth (poses, depth) is never touched. See
docs/realism.md for each model, its parameters and where the preset numbers come from.

```python
from cgsim.sim.realism import get_preset, CameraEffects, MotionBlur, REALISM_VARIANTS
cfg = WorldConfig.simple("office", preset="phone")
cfg = WorldConfig.simple("office", camera_effects=CameraEffects(motion_blur=MotionBlur(0.02)))
cfg = REALISM_VARIANTS["camera.rolling_shutter"](WorldConfig.simple("office"))
```
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Callable

import numpy as np

DEG = math.pi / 180.0
G = 9.80665


# =========================================================================== camera knobs

@dataclass(frozen=True, slots=True)
class MotionBlur:
    """Blur from the true motion during the exposure: the mean (in linear light) of images
    at times spread evenly over ``exposure_s`` seconds centred on the frame time.

    samples: the most time samples per frame. max_step_px: adaptive sampling, the count is
    chosen per frame from the true motion (poses and ground-truth depth) so that no pixel
    moves more than this between consecutive samples (0: always ``samples``); a still
    camera takes one. method: how a time sample's image is made, "render" (one more render
    per sample: correct parallax and occlusion, about 10 ms each at 160x120) or "warp" (the
    frame's own render reprojected through its ground-truth depth: ~1 ms a sample, but its
    bilinear resampling smooths about as much as a phone's blur does at these motions, see
    docs/realism.md; use it for long exposures / fast motion where renders would be many).
    """

    exposure_s: float = 0.015
    samples: int = 16
    max_step_px: float = 0.5
    method: str = "render"

    def __post_init__(self):
        _positive("MotionBlur.exposure_s", self.exposure_s)
        if int(self.samples) < 2:
            raise ValueError(f"MotionBlur.samples: need >= 2 renders, got {self.samples}")
        _sampling_checks("MotionBlur", self.max_step_px, self.method)


@dataclass(frozen=True, slots=True)
class AutoExposure:
    """A slow auto-exposure loop plus step changes of the scene illumination.

    target: mean linear brightness the loop drives to (0.18 = mid grey). time_constant_s:
    first-order loop time constant; the loop sees the *previous* frame (one frame of
    latency). gain_range: (min, max) total exposure gain. step_rate_hz: rate of a Poisson
    process of illumination changes (lights, windows), shared by all agents; at each step
    the illumination jumps to 2**N(0, step_stops) times the nominal.
    """

    target: float = 0.18
    time_constant_s: float = 0.5
    gain_range: tuple[float, float] = (0.5, 8.0)
    step_rate_hz: float = 0.05
    step_stops: float = 0.7

    def __post_init__(self):
        _positive("AutoExposure.target", self.target)
        _positive("AutoExposure.time_constant_s", self.time_constant_s)
        lo, hi = self.gain_range
        if not 0 < lo <= hi:
            raise ValueError(f"AutoExposure.gain_range: need 0 < min <= max, got {self.gain_range}")
        if self.step_rate_hz < 0 or self.step_stops < 0:
            raise ValueError("AutoExposure.step_rate_hz and step_stops must be >= 0")


@dataclass(frozen=True, slots=True)
class Vignetting:
    """Radial fall-off V(r) = 1 / (1 + a r^2)^2 (the cos^4 law's shape), r = 1 at the image
    corner, with ``a`` chosen so the corners keep 1 - strength of the centre's light."""

    strength: float = 0.3

    def __post_init__(self):
        if not 0 < self.strength < 1:
            raise ValueError(f"Vignetting.strength: must be in (0, 1), got {self.strength}")


@dataclass(frozen=True, slots=True)
class RollingShutter:
    """Rows are read out top to bottom over ``readout_s``; row r is exposed around
    t + (r / (H - 1) - 0.5) * readout_s (the centre row at the frame time). Without motion
    blur, up to ``strips`` images are spread over the readout (each row blends the two
    nearest). ``max_step_px`` and ``method`` as for :class:`MotionBlur` (with both knobs on,
    the smaller step wins and "render" wins over "warp")."""

    readout_s: float = 0.025
    strips: int = 9
    max_step_px: float = 0.5
    method: str = "render"

    def __post_init__(self):
        _positive("RollingShutter.readout_s", self.readout_s)
        if int(self.strips) < 2:
            raise ValueError(f"RollingShutter.strips: need >= 2, got {self.strips}")
        _sampling_checks("RollingShutter", self.max_step_px, self.method)


@dataclass(frozen=True, slots=True)
class SensorNoise:
    """Poisson-Gaussian noise in linear light: electrons e = v / gain * full_well_e,
    e' = Poisson(e) + N(0, read_noise_e^2), clipped at the full well, then gain and gamma."""

    full_well_e: float = 5000.0
    read_noise_e: float = 2.5

    def __post_init__(self):
        _positive("SensorNoise.full_well_e", self.full_well_e)
        if self.read_noise_e < 0:
            raise ValueError(f"SensorNoise.read_noise_e: must be >= 0, got {self.read_noise_e}")


@dataclass(frozen=True, slots=True)
class Jpeg:
    """JPEG round trip through OpenCV at ``quality`` (1-100)."""

    quality: int = 90

    def __post_init__(self):
        if not 1 <= int(self.quality) <= 100:
            raise ValueError(f"Jpeg.quality: must be in 1..100, got {self.quality}")


@dataclass(frozen=True, slots=True)
class FrameDrops:
    """Each frame (never frame 0) is dropped with ``drop_prob`` or delivered as a copy of
    the previous delivered image with ``duplicate_prob`` (seeded per frame index)."""

    drop_prob: float = 0.01
    duplicate_prob: float = 0.0

    def __post_init__(self):
        if not (0 <= self.drop_prob < 1 and 0 <= self.duplicate_prob < 1 and self.drop_prob + self.duplicate_prob < 1):
            raise ValueError(f"FrameDrops: probabilities must be in [0, 1) and sum < 1, got "
                             f"{self.drop_prob}, {self.duplicate_prob}")


@dataclass(frozen=True, slots=True)
class TimeSync:
    """Camera clock error: a frame taken at true time t is stamped
    t * (1 + drift_ppm * 1e-6) + offset_s. The IMU keeps the true clock."""

    offset_s: float = 0.005
    drift_ppm: float = 20.0


@dataclass(frozen=True, slots=True)
class CameraEffects:
    """The camera knobs; each None (off) by default. Order of application: exposure
    (motion blur / rolling shutter, in linear light), illumination and auto-exposure gain,
    vignetting, sensor noise, gamma + 8-bit quantisation, JPEG; then frame drops and
    duplicates, then time stamps."""

    motion_blur: MotionBlur | None = None
    auto_exposure: AutoExposure | None = None
    vignetting: Vignetting | None = None
    rolling_shutter: RollingShutter | None = None
    sensor_noise: SensorNoise | None = None
    jpeg: Jpeg | None = None
    frame_drops: FrameDrops | None = None
    time_sync: TimeSync | None = None

    @property
    def active(self) -> tuple[str, ...]:
        """Names of the knobs that are on."""
        return tuple(f.name for f in fields(self) if getattr(self, f.name) is not None)

    def __bool__(self) -> bool:
        return bool(self.active)

    @classmethod
    def from_dict(cls, d: dict) -> "CameraEffects":
        """From ``{knob: {param: value} | True | None}`` (True = the knob's defaults);
        unknown knob or parameter names raise ValueError naming them."""
        return _from_dict(cls, d, CAMERA_KNOBS, "camera effect")

    def to_dict(self) -> dict:
        return {k: _plain(asdict(getattr(self, k))) for k in self.active}


# =========================================================================== IMU knobs

@dataclass(frozen=True, slots=True)
class Saturation:
    """Outputs clipped per axis to +-gyro_range_rad_s and +-accel_range_m_s2."""

    gyro_range_rad_s: float = 2000 * DEG
    accel_range_m_s2: float = 8 * G

    def __post_init__(self):
        _positive("Saturation.gyro_range_rad_s", self.gyro_range_rad_s)
        _positive("Saturation.accel_range_m_s2", self.accel_range_m_s2)


@dataclass(frozen=True, slots=True)
class ScaleMisalignment:
    """A fixed 3x3 per sensor, M = (I + diag(s)) (I + [m]_x-like off-diagonals): scale
    errors s ~ N(0, scale_std^2) and small-angle axis misalignments ~ N(0, misalign_std^2)
    (rad) for each of the six off-diagonal entries (non-orthogonal axes), drawn per agent."""

    gyro_scale_std: float = 0.005
    accel_scale_std: float = 0.005
    gyro_misalign_std_rad: float = 0.1 * DEG
    accel_misalign_std_rad: float = 0.1 * DEG


@dataclass(frozen=True, slots=True)
class TurnOnBias:
    """A constant bias per run, ~ N(0, std^2) per axis, on top of the random walk."""

    gyro_std_rad_s: float = 0.5 * DEG
    accel_std_m_s2: float = 0.05


@dataclass(frozen=True, slots=True)
class BiasDrift:
    """Temperature-like slow drift per axis: A (1 - exp(-t / time_constant_s)) (warm-up)
    + B sin(2 pi t / period_s + phi); A ~ N(0, warmup^2), B ~ N(0, cycle^2), phi uniform."""

    gyro_warmup_rad_s: float = 0.1 * DEG
    accel_warmup_m_s2: float = 0.02
    time_constant_s: float = 300.0
    gyro_cycle_rad_s: float = 0.02 * DEG
    accel_cycle_m_s2: float = 0.005
    period_s: float = 120.0

    def __post_init__(self):
        _positive("BiasDrift.time_constant_s", self.time_constant_s)
        _positive("BiasDrift.period_s", self.period_s)


@dataclass(frozen=True, slots=True)
class SampleDrops:
    """Each IMU sample is lost with ``drop_prob`` (seeded per sample index)."""

    drop_prob: float = 0.001

    def __post_init__(self):
        if not 0 <= self.drop_prob < 1:
            raise ValueError(f"SampleDrops.drop_prob: must be in [0, 1), got {self.drop_prob}")


@dataclass(frozen=True, slots=True)
class ImuEffects:
    """The IMU knobs; each None (off) by default. Applied to the synthesised samples in
    this order: scale/misalignment, turn-on bias, drift, saturation, drops."""

    scale_misalignment: ScaleMisalignment | None = None
    turn_on_bias: TurnOnBias | None = None
    bias_drift: BiasDrift | None = None
    saturation: Saturation | None = None
    sample_drops: SampleDrops | None = None

    @property
    def active(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self) if getattr(self, f.name) is not None)

    def __bool__(self) -> bool:
        return bool(self.active)

    @classmethod
    def from_dict(cls, d: dict) -> "ImuEffects":
        """Like :meth:`CameraEffects.from_dict`."""
        return _from_dict(cls, d, IMU_KNOBS, "IMU effect")

    def to_dict(self) -> dict:
        return {k: _plain(asdict(getattr(self, k))) for k in self.active}


CAMERA_KNOBS: dict[str, type] = {"motion_blur": MotionBlur, "auto_exposure": AutoExposure,
                                 "vignetting": Vignetting, "rolling_shutter": RollingShutter,
                                 "sensor_noise": SensorNoise, "jpeg": Jpeg, "frame_drops": FrameDrops,
                                 "time_sync": TimeSync}
IMU_KNOBS: dict[str, type] = {"scale_misalignment": ScaleMisalignment, "turn_on_bias": TurnOnBias,
                              "bias_drift": BiasDrift, "saturation": Saturation, "sample_drops": SampleDrops}


EXPOSURE_METHODS = ("warp", "render")


def _sampling_checks(knob: str, max_step_px: float, method: str) -> None:
    if not max_step_px >= 0:
        raise ValueError(f"{knob}.max_step_px: must be >= 0 (0: no adaptive sampling), got {max_step_px}")
    if method not in EXPOSURE_METHODS:
        raise ValueError(f"{knob}.method: must be one of {EXPOSURE_METHODS}, got {method!r}")


def _positive(name: str, v: float) -> None:
    if not v > 0:
        raise ValueError(f"{name}: must be > 0, got {v}")


def _plain(x):
    """numpy / tuples -> YAML-friendly Python scalars and lists."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer, int)) and not isinstance(x, bool):
        return int(x)
    return x


def _from_dict(cls, d: dict, knobs: dict[str, type], what: str):
    unknown = sorted(set(d) - set(knobs))
    if unknown:
        raise ValueError(f"unknown {what}(s) {unknown}; known: {sorted(knobs)}")
    kw = {}
    for name, params in d.items():
        if params is None or params is False:
            continue
        knob = knobs[name]
        if params is True:
            params = {}
        if isinstance(params, knob):
            kw[name] = params
            continue
        bad = sorted(set(params) - {f.name for f in fields(knob)})
        if bad:
            raise ValueError(f"{what} {name!r}: unknown parameter(s) {bad}; known: "
                             f"{[f.name for f in fields(knob)]}")
        kw[name] = knob(**{k: tuple(v) if isinstance(v, list) else v for k, v in params.items()})
    return cls(**kw)


# =========================================================================== presets

@dataclass(frozen=True, slots=True)
class Preset:
    """A named realism level: camera and IMU effects and where the numbers come from."""

    name: str
    description: str
    camera: CameraEffects
    imu: ImuEffects


PRESETS: dict[str, Preset] = {
    "clean": Preset("clean", "no effects: the ideal pinhole camera and the IMU model alone",
                    CameraEffects(), ImuEffects()),
    "phone": Preset(
        "phone",
        "a consumer phone: 15 ms exposure, auto-exposure, vignetting, 25 ms rolling shutter, small-pixel "
        "noise, JPEG 90, rare drops; BMI160-class IMU errors",
        CameraEffects(
            motion_blur=MotionBlur(exposure_s=0.015, samples=16),
            auto_exposure=AutoExposure(target=0.18, time_constant_s=0.4, gain_range=(0.5, 8.0),
                                       step_rate_hz=0.03, step_stops=0.5),
            vignetting=Vignetting(strength=0.25),
            rolling_shutter=RollingShutter(readout_s=0.025),
            sensor_noise=SensorNoise(full_well_e=5000.0, read_noise_e=2.5),
            jpeg=Jpeg(quality=90),
            frame_drops=FrameDrops(drop_prob=0.01, duplicate_prob=0.005),
            time_sync=TimeSync(offset_s=0.005, drift_ppm=20.0),
        ),
        ImuEffects(
            scale_misalignment=ScaleMisalignment(0.005, 0.005, 0.1 * DEG, 0.1 * DEG),
            turn_on_bias=TurnOnBias(gyro_std_rad_s=0.5 * DEG, accel_std_m_s2=0.05),
            bias_drift=BiasDrift(),
            saturation=Saturation(gyro_range_rad_s=2000 * DEG, accel_range_m_s2=8 * G),
            sample_drops=SampleDrops(drop_prob=0.001),
        ),
    ),
    "harsh": Preset(
        "harsh",
        "a bad day: 40 ms exposure, strong AE swings, heavy noise, JPEG 60, 5 % drops, a slow rolling "
        "shutter, low IMU ranges that saturate in turns, 1 % scale errors, strong drift",
        CameraEffects(
            motion_blur=MotionBlur(exposure_s=0.04, samples=32),
            auto_exposure=AutoExposure(target=0.18, time_constant_s=1.0, gain_range=(0.25, 16.0),
                                       step_rate_hz=0.2, step_stops=1.5),
            vignetting=Vignetting(strength=0.5),
            rolling_shutter=RollingShutter(readout_s=0.033),
            sensor_noise=SensorNoise(full_well_e=1000.0, read_noise_e=6.0),
            jpeg=Jpeg(quality=60),
            frame_drops=FrameDrops(drop_prob=0.05, duplicate_prob=0.02),
            time_sync=TimeSync(offset_s=0.03, drift_ppm=100.0),
        ),
        ImuEffects(
            scale_misalignment=ScaleMisalignment(0.01, 0.01, 0.5 * DEG, 0.5 * DEG),
            turn_on_bias=TurnOnBias(gyro_std_rad_s=2.0 * DEG, accel_std_m_s2=0.2),
            bias_drift=BiasDrift(gyro_warmup_rad_s=0.5 * DEG, accel_warmup_m_s2=0.08, time_constant_s=60.0,
                                 gyro_cycle_rad_s=0.1 * DEG, accel_cycle_m_s2=0.02, period_s=30.0),
            saturation=Saturation(gyro_range_rad_s=125 * DEG, accel_range_m_s2=2 * G),
            sample_drops=SampleDrops(drop_prob=0.01),
        ),
    ),
}


def list_presets() -> list[str]:
    """The named presets: clean, phone, harsh."""
    return list(PRESETS)


def knob_preset_names() -> list[str]:
    """``camera.<knob>`` and ``imu.<knob>``: presets with one knob alone at its harsh strength
    (what ``cgsim ablate MISSION --what realism`` sweeps; valid wherever a preset name is)."""
    return [f"camera.{k}" for k in CAMERA_KNOBS] + [f"imu.{k}" for k in IMU_KNOBS]


def get_preset(name: str) -> Preset:
    """The preset called ``name`` (:func:`list_presets` or :func:`knob_preset_names`);
    KeyError naming it and the known presets otherwise."""
    if name in PRESETS:
        return PRESETS[name]
    kind, _, knob = str(name).partition(".")
    harsh = PRESETS["harsh"]
    if kind == "camera" and knob in CAMERA_KNOBS:
        return Preset(name, f"camera {knob} alone at its harsh strength",
                      CameraEffects(**{knob: getattr(harsh.camera, knob)}), ImuEffects())
    if kind == "imu" and knob in IMU_KNOBS:
        return Preset(name, f"IMU {knob} alone at its harsh strength",
                      CameraEffects(), ImuEffects(**{knob: getattr(harsh.imu, knob)}))
    raise KeyError(f"unknown realism preset {name!r}; known: {list(PRESETS)} or one knob alone: "
                   f"{knob_preset_names()}")


def resolve_effects(config) -> tuple[CameraEffects, ImuEffects]:
    """The effects a WorldConfig asks for: the preset's (if ``config.preset``), with
    explicitly given ``camera_effects`` / ``imu_effects`` replacing the preset's part."""
    preset = getattr(config, "preset", None)
    cam, imu = CameraEffects(), ImuEffects()
    if preset is not None:
        p = get_preset(preset)
        cam, imu = p.camera, p.imu
    if getattr(config, "camera_effects", None) is not None:
        cam = config.camera_effects
    if getattr(config, "imu_effects", None) is not None:
        imu = config.imu_effects
    return cam, imu


# =========================================================================== sweep variants

def _set(camera: CameraEffects | None = None, imu: ImuEffects | None = None,
         preset: str | None = None) -> Callable:
    def modify(config):
        return replace(config, preset=preset, camera_effects=camera, imu_effects=imu)
    return modify


def _variants() -> dict[str, Callable]:
    """clean / phone / harsh, then every knob alone at its harsh-preset strength (so a
    sweep shows what each effect costs at its worst) -> WorldConfig modifiers."""
    out: dict[str, Callable] = {"clean": _set(CameraEffects(), ImuEffects()),
                                "phone": _set(preset="phone"), "harsh": _set(preset="harsh")}
    harsh = PRESETS["harsh"]
    for k in CAMERA_KNOBS:
        out[f"camera.{k}"] = _set(CameraEffects(**{k: getattr(harsh.camera, k)}), ImuEffects())
    for k in IMU_KNOBS:
        out[f"imu.{k}"] = _set(CameraEffects(), ImuEffects(**{k: getattr(harsh.imu, k)}))
    return out


REALISM_VARIANTS: dict[str, Callable] = _variants()
"""name -> function(WorldConfig) -> WorldConfig for ``cgsim ablate MISSION --what realism``:
``clean``, ``phone``, ``harsh``, ``camera.<knob>``, ``imu.<knob>``."""


# =========================================================================== runtime

class RealismRuntime:
    """The per-World state of the effects: one camera pipeline and one IMU model per agent.

    Built by :meth:`cgsim.sim.world.World.__init__` when any knob is on; World.frame and
    World.imu_between delegate here. Seeds derive from (config.seed, agent index) and never
    touch the World's planning rng, so trajectories and ground truth stay bit-identical.
    """

    def __init__(self, config, intrinsics, n_agents: int):
        from .camera_effects import CameraPipeline
        from .imu_effects import ImuEffectsModel

        self.preset = getattr(config, "preset", None)
        self.camera_effects, self.imu_effects = resolve_effects(config)
        self.fps = float(config.fps)
        self.camera = ([CameraPipeline(self.camera_effects, intrinsics, config.fps, config.seed, i)
                        for i in range(n_agents)] if self.camera_effects else None)
        self.imu = ([ImuEffectsModel(self.imu_effects, config.imu_rate_hz, config.seed, i)
                     for i in range(n_agents)] if self.imu_effects else None)
        self._rays = None  # pixel rays of the intrinsics (for the warp), made on first use

    @classmethod
    def maybe(cls, config, intrinsics, n_agents: int) -> "RealismRuntime | None":
        """A runtime, or None when no knob is on (the World then behaves exactly as before)."""
        cam, imu = resolve_effects(config)
        return cls(config, intrinsics, n_agents) if (cam or imu) else None

    # ---------------------------------------------------------------- frames
    def is_dropped(self, agent: int, k: int) -> bool:
        return self.camera is not None and self.camera[agent].status(k) == "dropped"

    def last_delivered_before(self, agent: int, k: int) -> int | None:
        j = k - 1
        while j >= 0 and self.is_dropped(agent, j):
            j -= 1
        return j if j >= 0 else None

    def apply_imu(self, agent: int, samples):
        return samples if self.imu is None else self.imu[agent].apply(samples)

    def frame(self, world, agent: int, k: int):
        """(Frame, GroundTruth) of ``agent`` at frame k with the effects applied.

        Ground truth is exactly what the plain World gives (pose at the nominal time, depth
        rendered at that pose). ``gt.extra`` adds ``t_nominal``, ``status`` ("ok",
        "dropped", "duplicate") and the pipeline's ``exposure_s``, ``gain``,
        ``illumination``. A dropped frame's IMU samples go to the next delivered frame
        (its own ``frame.imu`` is empty): consumers should skip frames with
        ``gt.extra["dropped"]`` (or ``world.realism.is_dropped(i, k)``).
        """
        from cgsim.types import Frame, GroundTruth, ImuSamples

        from .camera_effects import PoseDepthSource

        t = float(world.frame_times[k])
        T = world.pose(agent, t)
        rgb, depth = world.renderer.render(agent, T)
        cam = self.camera[agent] if self.camera is not None else None
        status = cam.status(k) if cam is not None else "ok"
        j = self.last_delivered_before(agent, k)
        t_prev = float(world.frame_times[j]) if j is not None else -1.0 / world.config.imu_rate_hz * 0.5
        imu = ImuSamples.empty() if status == "dropped" else world.imu_between(agent, t_prev, t)
        extra = {"t_nominal": t, "status": status, "dropped": status == "dropped"}
        t_stamp = t
        if cam is not None:
            t_end = float(world.trajectories[agent].t_end - world.trajectories[agent].t_start)

            def clamp(tq):
                return np.clip(np.asarray(tq, dtype=np.float64), 0.0, t_end)

            def render_at(tq: float):
                return _render_rgb(world.renderer, agent, world.pose(agent, float(clamp(tq))))

            def pose_at(times):
                return np.asarray(world.pose(agent, clamp(times))).reshape(-1, 4, 4)

            def nominal(tq: float):
                Tq = world.pose(agent, float(clamp(tq)))
                return world.renderer.render(agent, Tq)[1], Tq

            if self._rays is None:
                from .camera_effects import pixel_rays

                self._rays = pixel_rays(world.intrinsics)
            source = PoseDepthSource(world.intrinsics, render_at, pose_at, nominal, method=cam.method,
                                     known={t: (depth, T)}, rays=self._rays)
            rgb, info = cam.capture(k, t, rgb, render_at, source)
            extra.update(info)
            t_stamp = cam.stamp(t)
        return (Frame(index=k, t=t_stamp, rgb=rgb, imu=imu),
                GroundTruth(T_world_cam=T, depth=depth, K=world.intrinsics.K, extra=extra))

    # ---------------------------------------------------------------- calibration
    def calibration(self, agent: int) -> dict:
        """``{"realism": {...}}`` for calib.yaml: the preset, every active knob's parameters
        and the per-agent draws (scale/misalignment matrices, turn-on biases, drift
        amplitudes). Plain Python types (YAML-safe)."""
        out = {"preset": self.preset, "camera": self.camera_effects.to_dict(), "imu": self.imu_effects.to_dict()}
        if self.imu is not None:
            out["imu_draws"] = self.imu[agent].calibration()
        return {"realism": _plain(out)}


def _render_rgb(renderer, agent: int, T):
    """RGB only (the extra exposure renders need no depth pass)."""
    keep = renderer.depth
    renderer.depth = False
    try:
        return renderer.render(agent, T)[0]
    finally:
        renderer.depth = keep
