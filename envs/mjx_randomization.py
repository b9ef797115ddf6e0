"""Per-seed randomisation of the MJX tracked world: what varies from run to run on hardware.

``MjxRandomization(...)(params, key)`` is a pure function of the key that returns the world's params with every
randomised quantity redrawn; `magic_jax.rollout.monte_carlo` vmaps it with the closed loop (no host loop). Every
drawn quantity is a leaf of `envs.mjx_tracked.MjxTrackedParams`, and so is every range it is drawn from
(`RandomizationRanges`, the params' ``randomization`` field, read when the loop is traced), so `make sweep` can
sweep both in one compiled loop. The randomiser itself holds only what the compiled loop depends on: which ranges
are drawn at all, the fields' correlation length, the camera and its blur kernel's radius, and whether the fault's
phase is drawn. ``r, ranges = MjxRandomization.of(**DEFAULT)`` builds both (every nonzero range drawn); a drawn
range at zero gives the unrandomised value, and ``MjxRandomization()`` leaves the params exactly as they are.

Ranges and their sources (``DEFAULT`` below; all are ours, chosen once, before any controller ran on them):

- **terrain, in space**: friction, friction softness (shear time constant) and motion resistance times
  ``1 + std * f(x, y)``, with f a smooth unit-variance random field per seed and per quantity (bilinear upsampling
  of a Gaussian grid with one node every ``field_cells`` cells, 2 m at 0.25 m cells), clipped to [0.5, 1.5].
  Friction 10 %: textbook rubber-soil coefficients vary by about 0.05-0.1 within one surface (grass 0.5-0.6,
  gravel 0.4-0.5); softness and resistance 20 %: soil moisture and compaction vary more than friction does.
  Per terrain class, a factor U[1 - j, 1 + j] on its friction (``friction_jitter``, the earlier "raked between
  runs" jitter; the same draw from the same key, so zero other ranges reproduce the earlier runs exactly).
- **slope angle** (where the scene has slopes): the ground turned rigidly about the world origin,
  `envs.mjx_tracked.MjxTrackedParams.ground_tilt` = (U[-2, 2] deg about x: cross-slope, U[-1, 1] deg about -y:
  grade). The slopes are graded soil, not machined: the angle a vehicle meets along its line changes with the
  line's offset and the raking between runs (`sec:experiments_mars_slopes_JPL` gives neither angle; ours: about
  15 % of the 12 deg cross-slope, and the crease between the slopes stays where it is, since the rotation is
  rigid). MJX places every geom from the traced geom_pos / geom_quat each step, so this is geometry the wheels
  drive on, not a change of gravity. The degradation's indoor floor is not tilted.
- **sensing**: visual-inertial odometry errs by a slow drift, not by white noise: a constant pose offset per run
  up to 1 cm, 1 cm, 0.3 deg (about 1 % of the slopes' 13.5 m path, a typical VIO drift; VN100-class yaw), plus
  per-step jitter of 1 mm, 1 mm, 0.1 deg. White pose noise at the drift's size (1 cm per step) is not what VIO
  gives and it breaks the position reference, which differentiates pose-derived quantities
  (`magic_jax.reference.PositionReference`: 20x per step at 20 Hz; measured: constant Phi's RMSE 0.065 -> 5.5 m
  on the slopes, 6 seeds). Body-velocity noise 0.02 m/s and 0.01 rad/s per step with a constant bias up to
  0.01 m/s and 0.005 rad/s per run (wheel odometry and gyro bias).
- **the camera image before the encoder** (`TerrainCamera`): per run, every terrain image is blurred by a Gaussian
  of sigma U[0, 1] px, then exposed, I -> clip(g I + o, 0, 1) with g U[0.8, 1.2] and o U[-0.02, 0.02], then
  encoded; the per-seed feature map (`MjxTrackedParams.feature_map`) is what the world reads. Exposure: the
  downward camera's auto-exposure follows the light, which changes between outdoor runs by about a quarter stop
  (the paper fitted neutral-density filters to keep its RealSense images consistent, footnote of
  `sec:experiments_mars_slopes_JPL`); the offset is black level and stray light, 2 % of full scale. Blur: motion
  blur (at 0.4 m/s the ground moves 2 mm in a 5 ms exposure, about a pixel of a downward camera) and focus; ours,
  in pixels of the 128-px terrain image. The default texture encoder works on logs, so the gain cancels in it
  except where the image clips (`magic_jax.vision.default_encoder`); the offset and the blur do not. Cost: one
  encoder pass per terrain image and seed, vmapped inside the compiled Monte-Carlo: blur, exposure and the texture
  encoder take 0.54 s for 40 seeds x 2 terrain images of 128 px (6.8 ms per image; 2-core CPU, loaded).
- **actuation**: the servos' speed gain x U[0.95, 1.05] (track tension, wear), the command reaching them up to
  20 ms late (4 physics substeps; network and driver latency), command noise 0.01 m/s and 0.01 rad/s.
- **the fault** (where enabled): degradation factor 0.7 +- 0.1, period 3 +- 0.5 s, switching phase U[0, period)
  (`tab:tracking_error_fault` gives 70 % and 3 s; how repeatable they are on hardware is not given).
- **start pose**: `MjxTrackedParams.init_noise`, drawn by ``reset`` from the run's key (unchanged).
- **the reference's timing**: the run's clock against the trajectory's, leaves ``delay`` and ``time_scale`` of
  `magic_jax.reference.PositionReference` (the world does not know the reference, so the draws are leaves of the
  per-seed reference; their ranges are the world params' like the others), drawn by ``MjxRandomization.reference``,
  which `magic_jax.rollout.seeded_rollout` calls with the seed's reference key and randomised params. Start delay
  U[0, 0.5 s]: the vehicle waits at rest up to 10 control periods before p_d starts (a run is started by hand,
  and the reference's t = 0 is not the first control step; ours). Time scale U[0.95, 1.05]: the trajectory's
  speed +-5 % per run (the paper gives neither its references' speeds nor how repeatable they were; ours, and the
  slopes' line still ends on the gravel: 13.5 m x 1.05 stays inside the 3 m margin).
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from magic_jax.vision.feature_map import build_feature_map


def smooth_field(key, shape, cells: float) -> jnp.ndarray:
    """(H, W) smooth random field of unit variance at the grid nodes: Gaussian values on a coarse grid with one node
    every ``cells`` cells, upsampled bilinearly."""
    H, W = shape
    gh, gw = int(H // cells) + 2, int(W // cells) + 2
    coarse = jax.random.normal(key, (gh, gw))
    # the H x W map lies inside the coarse grid's span, so every cell interpolates between four nodes
    ys = (jnp.arange(H) + 0.5) / cells
    xs = (jnp.arange(W) + 0.5) / cells
    y0, x0 = jnp.floor(ys).astype(jnp.int32), jnp.floor(xs).astype(jnp.int32)
    ty, tx = (ys - y0)[:, None], (xs - x0)[None, :]
    c = lambda dy, dx: coarse[(y0 + dy)[:, None], (x0 + dx)[None, :]]  # noqa: E731
    return (c(0, 0) * (1 - ty) * (1 - tx) + c(1, 0) * ty * (1 - tx) + c(0, 1) * (1 - ty) * tx + c(1, 1) * ty * tx)


def gaussian_blur(images: jnp.ndarray, sigma, radius: int) -> jnp.ndarray:
    """(..., h, w, c) images blurred by a separable Gaussian of std ``sigma`` [px] (traced), truncated at
    ``radius`` px (static), edges reflected; sigma <= 1e-3 gives the image back exactly."""
    if radius < 1:
        return images
    x = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    w = jnp.exp(-0.5 * (x / jnp.maximum(sigma, 1e-3)) ** 2)
    w = w / w.sum()
    lead = images.ndim - 3

    def along(img, axis):
        pad = [(0, 0)] * img.ndim
        pad[axis] = (radius, radius)
        p = jnp.pad(img, pad, mode="reflect")
        n = img.shape[axis]
        return sum(w[i] * jax.lax.slice_in_dim(p, i, i + n, axis=axis) for i in range(2 * radius + 1))

    return along(along(images, lead), lead + 1)


@dataclasses.dataclass(frozen=True, eq=False)
class TerrainCamera:
    """The images a scene's features come from and the encoder that makes them (what the camera randomisation
    needs). Equal when the images and the encoder are: runs of one scene share one compiled closed loop."""

    images: np.ndarray       # (K, h, w, 3) float32 RGB in [0, 1], one per terrain id
    encoder: Any

    def __post_init__(self):
        imgs = np.ascontiguousarray(np.asarray(self.images, np.float32))
        if imgs.ndim != 4 or imgs.shape[-1] != 3:
            raise ValueError(f"images must be (K, h, w, 3), got {imgs.shape}")
        object.__setattr__(self, "images", imgs)
        try:
            hash(self.encoder)
            enc = self.encoder
        except TypeError:        # an encoder holding weights: the same object only
            enc = id(self.encoder)
        object.__setattr__(self, "_key", (hashlib.sha1(imgs.tobytes()).hexdigest(), imgs.shape, enc))

    def __eq__(self, other):
        return isinstance(other, TerrainCamera) and self._key == other._key

    def __hash__(self):
        return hash(self._key)

    @classmethod
    def of_scene(cls, scene) -> "TerrainCamera":
        """The camera of an `envs.mjx_scenes.Scene`: its terrain images (terrain id order) and its encoder."""
        return cls(np.stack([scene.images[n] for n in scene.terrain_names]), scene.encoder)

    def feature_images(self, gain, offset, sigma, radius: int) -> jnp.ndarray:
        """(K, fh, fw, p): every image blurred (std ``sigma`` px), exposed (clip(gain I + offset, 0, 1)), encoded."""
        img = gaussian_blur(jnp.asarray(self.images), sigma, radius)
        return self.encoder(jnp.clip(gain * img + offset, 0.0, 1.0))


# Every range, with its shape (None: (J,), one per terrain class or one for all). Each is a traced leaf of the
# world's params (`RandomizationRanges` in `envs.mjx_tracked.MjxTrackedParams.randomization`); whether it is drawn
# at all is the randomiser's static ``draws``.
RANGE_SHAPES = {
    "friction_jitter": None, "friction_field_std": (), "shear_field_std": (), "resistance_field_std": (),
    "pose_noise_std": (3,), "pose_bias_max": (3,), "vel_noise_std": (2,), "vel_bias_max": (2,),
    "servo_gain_range": (), "cmd_delay_max": (), "cmd_noise_std": (2,),
    "fault_factor_range": (), "fault_period_range": (), "slope_tilt_max": (2,),
    "ref_delay_max": (), "ref_time_scale_range": (),
    "exposure_gain_range": (), "exposure_offset_max": (), "blur_sigma_max": (),
}
BELOW_ONE = ("friction_jitter", "servo_gain_range", "ref_time_scale_range", "exposure_gain_range")  # factors > 0
CAMERA_RANGES = ("exposure_gain_range", "exposure_offset_max", "blur_sigma_max")
REFERENCE_RANGES = ("ref_delay_max", "ref_time_scale_range")


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


@struct.dataclass
class RandomizationRanges:
    """The per-run ranges of the module docstring, each a float32 array: the pytree leaf
    `envs.mjx_tracked.MjxTrackedParams.randomization` that `MjxRandomization` reads when it is traced. Runs that
    differ only in these values share one compiled closed loop, so a sweep can vary them. Build with ``of``."""

    friction_jitter: jnp.ndarray        # (J,) per terrain class (J = K) or one for all: friction x U[1 - j, 1 + j]
    friction_field_std: jnp.ndarray     # () relative std of the smooth friction field
    shear_field_std: jnp.ndarray        # () ... of the friction softness (shear time constant)
    resistance_field_std: jnp.ndarray   # () ... of the motion resistance
    pose_noise_std: jnp.ndarray         # (3,) [m, m, rad] per step (jitter)
    pose_bias_max: jnp.ndarray          # (3,) [m, m, rad] per run, U[-b, b] (drift)
    vel_noise_std: jnp.ndarray          # (2,) [m/s, rad/s] per step
    vel_bias_max: jnp.ndarray           # (2,) [m/s, rad/s] per run, U[-b, b]
    servo_gain_range: jnp.ndarray       # () servo gain x U[1 - g, 1 + g]
    cmd_delay_max: jnp.ndarray          # () [s] U[0, max]
    cmd_noise_std: jnp.ndarray          # (2,) [m/s, rad/s] per step
    fault_factor_range: jnp.ndarray     # () degradation factor + U[-r, r] (clipped to [0, 1])
    fault_period_range: jnp.ndarray     # () [s] period + U[-r, r]
    slope_tilt_max: jnp.ndarray         # (2,) [rad] ground tilt U[-m, m] (cross-slope, grade)
    ref_delay_max: jnp.ndarray          # () [s] the reference starts U[0, max] late
    ref_time_scale_range: jnp.ndarray   # () the reference's clock runs x U[1 - r, 1 + r]
    exposure_gain_range: jnp.ndarray    # () camera image x U[1 - g, 1 + g]
    exposure_offset_max: jnp.ndarray    # () ... + U[-o, o] (full scale 1)
    blur_sigma_max: jnp.ndarray         # () [px] Gaussian blur std U[0, max], before the exposure

    @classmethod
    def of(cls, **ranges) -> "RandomizationRanges":
        """The ranges from numbers (tuples for the vector ones, as in ``DEFAULT`` and the other dicts below), absent
        ones zero; ValueError naming the range for an unknown name, a wrong length or a value out of range."""
        unknown = sorted(set(ranges) - set(RANGE_SHAPES))
        if unknown:
            raise ValueError(f"unknown randomisation range(s) {unknown}; expected some of {list(RANGE_SHAPES)}")
        out = {}
        for name, shape in RANGE_SHAPES.items():
            v = ranges.get(name, (0.0,) if shape is None else np.zeros(shape))
            try:
                a = np.asarray(v, np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"randomisation range {name} must be numbers, got {v!r}") from None
            if shape is None and (a.ndim != 1 or a.size < 1):
                raise ValueError(f"randomisation range {name} must be a non-empty list (one per terrain class, or one "
                                 f"for all), got {v!r}")
            if shape is not None and a.shape != shape:
                raise ValueError(f"randomisation range {name} must be " + (f"a list of {shape[0]} numbers" if shape
                                                                           else "a number") + f", got {v!r}")
            out[name] = jnp.asarray(a, jnp.float32)
        return cls(**out).validate()

    def validate(self) -> "RandomizationRanges":
        """ValueError naming the range for a wrong shape, or a value that is negative, not finite or (for a factor's
        range) >= 1; traced leaves are skipped. Returns self."""
        for name, shape in RANGE_SHAPES.items():
            x = getattr(self, name)
            s = np.shape(x)
            if (len(s) < 1) if shape is None else (shape and s[-1:] != shape):
                raise ValueError(f"randomisation range {name} has shape {s}, expected {shape or '(J,)'}")
            if not _concrete(x):
                continue
            a = np.asarray(x)
            if not (np.isfinite(a).all() and (a >= 0).all()):
                raise ValueError(f"randomisation range {name} must be finite and >= 0, got {a.tolist()}")
            if name in BELOW_ONE and (a >= 1).any():
                raise ValueError(f"randomisation range {name} must be < 1 (the factor it draws stays positive), "
                                 f"got {a.tolist()}")
        return self

    def nonzero(self) -> tuple:
        """The names of the ranges with a nonzero entry (concrete values), friction_jitter left out."""
        return tuple(n for n in RANGE_SHAPES if n != "friction_jitter" and np.any(np.asarray(getattr(self, n))))


@dataclasses.dataclass(frozen=True)
class MjxRandomization:
    """The static part of the per-run randomisation (module docstring): which ranges are drawn at all, the fields'
    correlation length, the camera and the blur kernel's radius, and whether the fault's phase is drawn. The ranges
    themselves are the params' leaves (``params.randomization``, `RandomizationRanges`), read when traced. Frozen and
    hashable: runs with equal settings share one compiled closed loop whatever their ranges' values.

    ``MjxRandomization.of(**ranges)`` gives (randomiser, ranges), drawing every nonzero range; then
    ``r(params.replace(randomization=ranges), key)``. The per-terrain friction jitter is drawn whenever the params
    hold ranges (a zero jitter multiplies by exactly 1); a range drawn at zero gives the unrandomised value (a zero
    offset, a factor of exactly 1). ``MjxRandomization()`` draws nothing else; on params without ranges, nothing."""

    draws: tuple = ()                    # names of the RandomizationRanges drawn (field order); the others: not at all
    field_cells: float = 8.0             # correlation length of the fields [cells]
    fault_phase: bool = False            # switching phase U[0, period)
    camera: TerrainCamera | None = None  # the scene's images and encoder (needed by the camera ranges)
    blur_radius: int = 0                 # [px] the blur kernel's truncation (``of``: ceil(3 blur_sigma_max))

    def __post_init__(self):
        draws = tuple(self.draws)
        unknown = sorted(set(draws) - set(RANGE_SHAPES) | ({"friction_jitter"} & set(draws)))
        if unknown:
            raise ValueError(f"draws: unknown {unknown}; expected names of RandomizationRanges other than "
                             f"friction_jitter (always drawn)")
        object.__setattr__(self, "draws", tuple(n for n in RANGE_SHAPES if n in draws))
        if not self.field_cells > 0:
            raise ValueError(f"field_cells must be > 0, got {self.field_cells}")
        if not isinstance(self.fault_phase, bool):
            raise ValueError(f"fault_phase must be True or False, got {self.fault_phase!r}")
        if not (isinstance(self.blur_radius, int) and self.blur_radius >= 0):
            raise ValueError(f"blur_radius must be an int >= 0, got {self.blur_radius!r}")
        if self.randomizes_camera and self.camera is None:
            raise ValueError("the camera ranges need the scene's images and encoder: "
                             "camera=TerrainCamera.of_scene(scene)")

    @classmethod
    def of(cls, field_cells: float = 8.0, fault_phase: bool = False, camera: TerrainCamera | None = None,
           **ranges) -> tuple["MjxRandomization", RandomizationRanges]:
        """(randomiser, ranges) of the keyword ranges (``DEFAULT``, ``FAULT``, ... below): `RandomizationRanges.of`
        and the randomiser that draws every nonzero one, its blur kernel cut at ceil(3 blur_sigma_max) px."""
        rr = RandomizationRanges.of(**ranges)
        radius = math.ceil(3 * float(ranges.get("blur_sigma_max", 0.0)))
        return cls(draws=rr.nonzero(), field_cells=float(field_cells), fault_phase=bool(fault_phase), camera=camera,
                   blur_radius=radius), rr

    @property
    def randomizes_camera(self) -> bool:
        """Whether the camera image is redrawn (its three ranges are drawn together, any of them in ``draws``)."""
        return any(n in self.draws for n in CAMERA_RANGES)

    @property
    def retimes_reference(self) -> bool:
        return any(n in self.draws for n in REFERENCE_RANGES)

    def not_drawn(self, ranges: RandomizationRanges) -> tuple:
        """The ranges of ``ranges`` (concrete) this randomiser would not apply as given: nonzero ones it does not
        draw, and a blur_sigma_max whose 3 sigma is past ``blur_radius`` (the kernel would cut its Gaussian short)."""
        drawn = set(self.draws) | (set(CAMERA_RANGES) if self.randomizes_camera else set())
        out = [n for n in ranges.nonzero() if n not in drawn]
        if "blur_sigma_max" not in out and math.ceil(3 * float(ranges.blur_sigma_max)) > self.blur_radius:
            out.append("blur_sigma_max")
        return tuple(out)

    def _ranges(self, params) -> RandomizationRanges:
        rr = params.randomization
        if rr is None:
            raise ValueError(f"this randomiser draws {list(self.draws) or ['the fault phase']} but the params hold no "
                             f"ranges: params.replace(randomization=ranges) (MjxRandomization.of returns both)")
        return rr

    def camera_draw(self, ranges: RandomizationRanges, key):
        """(gain, offset, blur sigma [px]) of the seed whose randomisation key is ``key``."""
        k = jax.random.split(jax.random.fold_in(key, 2), 4)
        u = lambda kk: jax.random.uniform(kk, (), minval=-1.0, maxval=1.0)  # noqa: E731
        return (1.0 + ranges.exposure_gain_range * u(k[1]), ranges.exposure_offset_max * u(k[2]),
                ranges.blur_sigma_max * jax.random.uniform(k[3], ()))

    def reference(self, reference, params, key):
        """The seed's reference: ``reference`` (a `magic_jax.reference.PositionReference`) with its start delay and
        time scale drawn from ``key`` within the ranges of ``params`` (the seed's world params); unchanged (the same
        object) when neither is drawn. `magic_jax.rollout.seeded_rollout` calls it with the seed's reference key."""
        if not self.retimes_reference:
            return reference
        rr = self._ranges(params)
        k_delay, k_scale = jax.random.split(key)
        kw = {}
        if "ref_delay_max" in self.draws:
            kw["delay"] = rr.ref_delay_max * jax.random.uniform(k_delay, ())
        if "ref_time_scale_range" in self.draws:
            kw["time_scale"] = 1.0 + rr.ref_time_scale_range * jax.random.uniform(k_scale, (), minval=-1.0,
                                                                                   maxval=1.0)
        return reference.replace(**kw)

    def __call__(self, params, key):
        if params.randomization is None and not (self.draws or self.fault_phase):
            return params
        rr = self._ranges(params)
        # the per-class friction jitter draws from the key itself, as the earlier FrictionJitter did
        j = rr.friction_jitter
        scale = 1.0 + j * jax.random.uniform(key, j.shape, minval=-1.0, maxval=1.0)
        p = params.replace(terrain_friction=params.terrain_friction * scale)
        k = jax.random.split(jax.random.fold_in(key, 1), 10)
        shape = params.terrain_map.shape[-2:]
        fields = {}
        for name, kk, std in (("friction_field", k[0], "friction_field_std"),
                              ("shear_field", k[1], "shear_field_std"),
                              ("resistance_field", k[2], "resistance_field_std")):
            if std in self.draws:
                fields[name] = jnp.clip(1.0 + getattr(rr, std) * smooth_field(kk, shape, self.field_cells), 0.5, 1.5)
        p = p.replace(**fields)
        if "shear_field" in fields:
            # the friction constraint's time constant stays >= 2 physics steps (MuJoCo's stability limit)
            floor = 0.010 / jnp.maximum(params.terrain_shear.min(), 1e-6)
            p = p.replace(shear_field=jnp.maximum(p.shear_field, floor))
        u = lambda kk, n=(): jax.random.uniform(kk, n, minval=-1.0, maxval=1.0)  # noqa: E731
        on = self.draws
        if "pose_noise_std" in on:
            p = p.replace(pose_noise_std=rr.pose_noise_std)
        if "pose_bias_max" in on:
            p = p.replace(pose_bias=rr.pose_bias_max * u(k[9], (3,)))
        if "vel_noise_std" in on:
            p = p.replace(vel_noise_std=rr.vel_noise_std)
        if "vel_bias_max" in on:
            p = p.replace(vel_bias=rr.vel_bias_max * u(k[3], (2,)))
        if "servo_gain_range" in on:
            p = p.replace(servo_gain=1.0 + rr.servo_gain_range * u(k[4]))
        if "cmd_delay_max" in on:
            p = p.replace(cmd_delay=rr.cmd_delay_max * jax.random.uniform(k[5], ()))
        if "cmd_noise_std" in on:
            p = p.replace(cmd_noise_std=rr.cmd_noise_std)
        k2 = jax.random.split(jax.random.fold_in(key, 2), 4)     # the quantities added later: their own stream
        if "slope_tilt_max" in on:
            p = p.replace(ground_tilt=rr.slope_tilt_max * u(k2[0], (2,)))
        if self.randomizes_camera:
            gain, offset, sigma = self.camera_draw(rr, key)
            fimgs = self.camera.feature_images(gain, offset, sigma, self.blur_radius)
            p = p.replace(feature_map=build_feature_map(fimgs, p.terrain_map, p.terrain_map.shape[-2:]))
        d = p.degradation
        if "fault_factor_range" in on:
            d = d.replace(factor=jnp.clip(d.factor + rr.fault_factor_range * u(k[6]), 0.0, 1.0))
        if "fault_period_range" in on:
            d = d.replace(period=jnp.maximum(d.period + rr.fault_period_range * u(k[7]), 0.1))
        if self.fault_phase:
            d = d.replace(phase=d.period * jax.random.uniform(k[8], ()))
        return p.replace(degradation=d)


DEFAULT = dict(friction_field_std=0.10, shear_field_std=0.20, resistance_field_std=0.20, field_cells=8.0,
               pose_noise_std=(0.001, 0.001, 0.0017), pose_bias_max=(0.01, 0.01, 0.005),
               vel_noise_std=(0.02, 0.01), vel_bias_max=(0.01, 0.005),
               servo_gain_range=0.05, cmd_delay_max=0.02, cmd_noise_std=(0.01, 0.01))
FAULT = dict(fault_factor_range=0.1, fault_period_range=0.5, fault_phase=True)
REFERENCE = dict(ref_delay_max=0.5, ref_time_scale_range=0.05)
SLOPE = dict(slope_tilt_max=(0.0349066, 0.0174533))     # 2 deg, 1 deg
CAMERA = dict(exposure_gain_range=0.2, exposure_offset_max=0.02, blur_sigma_max=1.0)

