"""Per-seed randomisation of the MJX tracked world: what varies from run to run on hardware.

``MjxRandomization(...)(params, key)`` is a pure function of the key that returns the world's params with every
randomised quantity redrawn; `magic_jax.rollout.monte_carlo` vmaps it with the closed loop (no host loop), and
every quantity is a leaf of `envs.mjx_tracked.MjxTrackedParams`, so `make sweep` can sweep it too. Each range is
a field; all zero (``MjxRandomization()``) leaves the params exactly as they are.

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
  `magic_jax.reference.PositionReference` (the world does not know the reference, so these are leaves of the
  per-seed reference, not of the world's params), drawn by ``MjxRandomization.reference`` from the seed's
  reference key (`RandomTiming`, the Monte-Carlo's ``make_reference``). Start delay U[0, 0.5 s]: the vehicle
  waits at rest up to 10 control periods before p_d starts (a run is started by hand, and the reference's t = 0
  is not the first control step; ours). Time scale U[0.95, 1.05]: the trajectory's speed +-5 % per run (the
  paper gives neither its references' speeds nor how repeatable they were; ours, and the slopes' line still ends
  on the gravel: 13.5 m x 1.05 stays inside the 3 m margin).
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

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


@dataclasses.dataclass(frozen=True)
class MjxRandomization:
    """Ranges of what varies per run (module docstring). Frozen and hashable: runs with equal ranges share one
    compiled closed loop. Every field zero: the params come back unchanged."""

    friction_jitter: tuple = (0.0,)          # per terrain class (or one for all): friction x U[1 - j, 1 + j]
    friction_field_std: float = 0.0          # relative std of the smooth friction field
    shear_field_std: float = 0.0             # ... of the friction softness (shear time constant)
    resistance_field_std: float = 0.0        # ... of the motion resistance
    field_cells: float = 8.0                 # correlation length of the fields [cells]
    pose_noise_std: tuple = (0.0, 0.0, 0.0)  # [m, m, rad] per step (jitter)
    pose_bias_max: tuple = (0.0, 0.0, 0.0)   # [m, m, rad] per run, U[-b, b] (drift)
    vel_noise_std: tuple = (0.0, 0.0)        # [m/s, rad/s] per step
    vel_bias_max: tuple = (0.0, 0.0)         # [m/s, rad/s] per run, U[-b, b]
    servo_gain_range: float = 0.0            # servo gain x U[1 - g, 1 + g]
    cmd_delay_max: float = 0.0               # [s] U[0, max]
    cmd_noise_std: tuple = (0.0, 0.0)        # [m/s, rad/s] per step
    fault_factor_range: float = 0.0          # degradation factor + U[-r, r] (clipped to [0, 1])
    fault_period_range: float = 0.0          # [s] period + U[-r, r]
    fault_phase: bool = False                # switching phase U[0, period)
    slope_tilt_max: tuple = (0.0, 0.0)       # [rad] ground tilt U[-m, m] (cross-slope, grade)
    ref_delay_max: float = 0.0               # [s] the reference starts U[0, max] late
    ref_time_scale_range: float = 0.0        # the reference's clock runs x U[1 - r, 1 + r]
    exposure_gain_range: float = 0.0         # camera image x U[1 - g, 1 + g]
    exposure_offset_max: float = 0.0         # ... + U[-o, o] (full scale 1)
    blur_sigma_max: float = 0.0              # [px] Gaussian blur std U[0, max], before the exposure
    camera: TerrainCamera | None = None      # the scene's images and encoder (needed by the three above)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if f.name in ("fault_phase", "camera"):
                continue
            if not all(isinstance(x, (int, float)) and x >= 0 for x in vals):
                raise ValueError(f"randomisation range {f.name} must be >= 0, got {v!r}")
        if self.field_cells <= 0:
            raise ValueError(f"field_cells must be > 0, got {self.field_cells}")
        if self.randomizes_camera and self.camera is None:
            raise ValueError("the camera ranges need the scene's images and encoder: "
                             "camera=TerrainCamera.of_scene(scene)")
        if self.exposure_gain_range >= 1:
            raise ValueError(f"exposure_gain_range must be < 1, got {self.exposure_gain_range}")
        if self.servo_gain_range >= 1 or max(self.friction_jitter) >= 1 or self.ref_time_scale_range >= 1:
            raise ValueError("servo_gain_range, friction_jitter and ref_time_scale_range must be < 1 (factors stay "
                             "positive)")

    @property
    def randomizes_camera(self) -> bool:
        return bool(self.exposure_gain_range or self.exposure_offset_max or self.blur_sigma_max)

    def camera_draw(self, key):
        """(gain, offset, blur sigma [px]) of the seed whose randomisation key is ``key``."""
        k = jax.random.split(jax.random.fold_in(key, 2), 4)
        u = lambda kk: jax.random.uniform(kk, (), minval=-1.0, maxval=1.0)  # noqa: E731
        return (1.0 + self.exposure_gain_range * u(k[1]), self.exposure_offset_max * u(k[2]),
                self.blur_sigma_max * jax.random.uniform(k[3], ()))

    @property
    def retimes_reference(self) -> bool:
        return bool(self.ref_delay_max or self.ref_time_scale_range)

    def reference(self, reference, key):
        """The seed's reference: ``reference`` (a `magic_jax.reference.PositionReference`) with its start delay and
        time scale drawn from ``key``; unchanged (the same object) when both ranges are zero."""
        if not self.retimes_reference:
            return reference
        k_delay, k_scale = jax.random.split(key)
        kw = {}
        if self.ref_delay_max:
            kw["delay"] = self.ref_delay_max * jax.random.uniform(k_delay, ())
        if self.ref_time_scale_range:
            kw["time_scale"] = 1.0 + self.ref_time_scale_range * jax.random.uniform(k_scale, (), minval=-1.0,
                                                                                     maxval=1.0)
        return reference.replace(**kw)

    def __call__(self, params, key):
        # the per-class friction jitter draws from the key itself, as the earlier FrictionJitter did
        j = jnp.asarray(self.friction_jitter, jnp.float32)
        scale = 1.0 + j * jax.random.uniform(key, j.shape, minval=-1.0, maxval=1.0)
        p = params.replace(terrain_friction=params.terrain_friction * scale)
        k = jax.random.split(jax.random.fold_in(key, 1), 10)
        shape = params.terrain_map.shape[-2:]

        def field(kk, std):
            if std == 0:
                return None
            return jnp.clip(1.0 + std * smooth_field(kk, shape, self.field_cells), 0.5, 1.5)

        fields = {}
        for name, kk, std in (("friction_field", k[0], self.friction_field_std),
                              ("shear_field", k[1], self.shear_field_std),
                              ("resistance_field", k[2], self.resistance_field_std)):
            f = field(kk, std)
            if f is not None:
                fields[name] = f
        p = p.replace(**fields)
        if "shear_field" in fields:
            # the friction constraint's time constant stays >= 2 physics steps (MuJoCo's stability limit)
            floor = 0.010 / jnp.maximum(params.terrain_shear.min(), 1e-6)
            p = p.replace(shear_field=jnp.maximum(p.shear_field, floor))
        u = lambda kk, n=(): jax.random.uniform(kk, n, minval=-1.0, maxval=1.0)  # noqa: E731
        if any(self.pose_noise_std):
            p = p.replace(pose_noise_std=jnp.asarray(self.pose_noise_std, jnp.float32))
        if any(self.pose_bias_max):
            p = p.replace(pose_bias=jnp.asarray(self.pose_bias_max, jnp.float32) * u(k[9], (3,)))
        if any(self.vel_noise_std):
            p = p.replace(vel_noise_std=jnp.asarray(self.vel_noise_std, jnp.float32))
        if any(self.vel_bias_max):
            p = p.replace(vel_bias=jnp.asarray(self.vel_bias_max, jnp.float32) * u(k[3], (2,)))
        if self.servo_gain_range:
            p = p.replace(servo_gain=1.0 + self.servo_gain_range * u(k[4]))
        if self.cmd_delay_max:
            p = p.replace(cmd_delay=self.cmd_delay_max * jax.random.uniform(k[5], ()))
        if any(self.cmd_noise_std):
            p = p.replace(cmd_noise_std=jnp.asarray(self.cmd_noise_std, jnp.float32))
        k2 = jax.random.split(jax.random.fold_in(key, 2), 4)     # the quantities added later: their own stream
        if any(self.slope_tilt_max):
            p = p.replace(ground_tilt=jnp.asarray(self.slope_tilt_max, jnp.float32) * u(k2[0], (2,)))
        if self.randomizes_camera:
            gain, offset, sigma = self.camera_draw(key)
            fimgs = self.camera.feature_images(gain, offset, sigma, math.ceil(3 * self.blur_sigma_max))
            p = p.replace(feature_map=build_feature_map(fimgs, p.terrain_map, p.terrain_map.shape[-2:]))
        d = p.degradation
        if self.fault_factor_range:
            d = d.replace(factor=jnp.clip(d.factor + self.fault_factor_range * u(k[6]), 0.0, 1.0))
        if self.fault_period_range:
            d = d.replace(period=jnp.maximum(d.period + self.fault_period_range * u(k[7]), 0.1))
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


@dataclasses.dataclass(frozen=True, eq=False)
class RandomTiming:
    """``make_reference`` of `magic_jax.rollout.monte_carlo`: key -> ``randomization.reference(reference, key)``,
    pure in the key and vmapped with the closed loop. Hashed by identity (the reference holds arrays): make it
    once per run, so every controller's runs share one compiled closed loop."""

    reference: Any
    randomization: MjxRandomization

    def __call__(self, key):
        return self.randomization.reference(self.reference, key)
