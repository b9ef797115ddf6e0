"""Terrain scenes for the MuJoCo/MJX tracked vehicle: flat ground with a terrain map, and two slopes in a row.

A scene is the compiled MjModel (the vehicle of `assets/gvrbot.xml` plus ground planes and one explicit
wheel-ground contact pair per wheel and plane), the ground surface as planes, a terrain map (rows along
inertial y, columns along inertial x, cell (0, 0) at ``origin``: the convention of `envs.terrain`), one
image per terrain (drawn by `magic_jax.vision.terrain_images`, the generator of every world, or loaded from
a .png/.jpg/.jpeg file named in ``images``), and a feature map made from those images by any encoder
(default: `magic_jax.vision.encoders.default_encoder`, the analytic world's choice too), each terrain's
feature image tiled over its cells as in `sec:simulation`.

Terrains differ physically in three numbers, all about the wheel-ground contact or what loads it: the
Coulomb friction coefficient (the traction limit), the softness of the friction constraint (how far the
contact creeps under traction, like soil shearing), and a horizontal motion resistance [N s/m] standing for
soil compaction and bulldozing (what demands traction in steady driving). All are leaves of the world's
params; slip emerges from them in the MuJoCo contact solver.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import mujoco
import numpy as np

from envs import mjx_constants as C
from magic_jax.vision import terrain_images
from magic_jax.vision.encoders import default_encoder
from magic_jax.vision.feature_map import build_feature_map


@dataclasses.dataclass(frozen=True)
class Terrain:
    """Physical and visual description of one terrain type."""

    name: str
    friction: float      # Coulomb coefficient of the wheel-ground contact (the traction limit)
    resistance: float    # [N s/m] horizontal motion resistance of the vehicle on this terrain
    shear: float         # [s] time constant of the contact's friction constraint (soil shear softness)
    rgb: tuple[float, float, float]  # colour of the terrain's plane in the MuJoCo scene


# Friction: textbook rubber-track values (dry concrete ~0.9, flagstone ~0.85, grass ~0.55, loose gravel ~0.45,
# dry sand ~0.35, wet ice < 0.1). Resistance: 30 N s/m on hard ground (0.18 m g at 1 m/s for the 17 kg vehicle),
# more on soft soil. Shear: MuJoCo's friction-constraint time constant (pair solreffriction); 0.02 s (= the
# normal direction's) is hard ground, larger values let the contact creep in proportion to the traction it
# carries, as soft soil shears (the role of the shear-deformation modulus in Janosi-Hanamoto terramechanics).
# With a viscous resistance the creep is a fixed fraction of the speed: a B scaling emerges from the contact.
# Chosen once, before any controller ran on them; not tuned to a paper number.
TERRAINS: dict[str, Terrain] = {t.name: t for t in (
    Terrain("concrete", 0.90, 30.0, 0.02, (0.62, 0.62, 0.60)),   # nominal (CAST floor); system identification
    Terrain("grass", 0.55, 60.0, 0.20, (0.25, 0.50, 0.18)),
    Terrain("sand", 0.35, 90.0, 0.40, (0.80, 0.70, 0.45)),
    Terrain("ice", 0.08, 10.0, 0.02, (0.80, 0.90, 0.97)),
    Terrain("flagstone", 0.85, 30.0, 0.02, (0.55, 0.45, 0.38)),  # grippy slope (`sec:experiments_mars_slopes_JPL`)
    Terrain("gravel", 0.45, 60.0, 0.30, (0.50, 0.47, 0.44)),     # slipping slope: creeps and slumps
)}

IMAGE_SHAPE = (128, 128)                   # per-terrain image size [px] used for the scene feature maps


@dataclasses.dataclass(frozen=True)
class Scene:
    """Everything a world needs to know about one scene; numpy only (static under jit)."""

    name: str
    model: mujoco.MjModel
    terrain_names: tuple[str, ...]
    terrain_map: np.ndarray     # (Hm, Wm) int32 terrain ids (index into terrain_names)
    cell_size: float            # [m]
    origin: np.ndarray          # (2,) [m] corner of cell (0, 0)
    planes: np.ndarray          # (P, 4) unit normal n (n_z > 0) and offset d of each ground plane n . p = d
    images: dict                # terrain name -> float32 (h, w, 3) RGB in [0, 1]
    feature_images: np.ndarray  # (K, fh, fw, p) float32: each terrain's image through the encoder
    feature_map: np.ndarray     # (Hm, Wm, p) float32: feature_images tiled over terrain_map
    start_pose: np.ndarray      # (3,) default x, y, psi
    encoder: object = None      # the encoder that made feature_images (what a camera randomisation re-runs)

    def feature_map_for(self, terrain_map) -> np.ndarray:
        """The feature map (Hm, Wm, p) of another terrain map over this scene's terrains."""
        tm = _check_map(terrain_map, len(self.terrain_names))
        return np.asarray(build_feature_map(self.feature_images, tm, tm.shape), np.float32)

    def one_hot(self) -> "Scene":
        """This scene with each terrain's features replaced by the one-hot of its id (feature images of 1 x 1
        cells, so a map laid out anew from them stays one-hot): what a ceiling's oracle basis reads."""
        k = len(self.terrain_names)
        onehot = np.eye(k, dtype=np.float32)
        return dataclasses.replace(self, feature_images=onehot.reshape(k, 1, 1, k),
                                   feature_map=onehot[np.asarray(self.terrain_map)])

    @property
    def friction(self) -> np.ndarray:
        return np.array([TERRAINS[n].friction for n in self.terrain_names], np.float32)

    @property
    def resistance(self) -> np.ndarray:
        return np.array([TERRAINS[n].resistance for n in self.terrain_names], np.float32)

    @property
    def shear(self) -> np.ndarray:
        return np.array([TERRAINS[n].shear for n in self.terrain_names], np.float32)


# ----------------------------------------------------------------------------------------------- images

def terrain_image(name: str, seed: int = 0, shape: tuple[int, int] = IMAGE_SHAPE) -> np.ndarray:
    """Float32 RGB in [0, 1] of a generator name or an image file, at the scenes' image size.

    Every terrain of TERRAINS has a generator in `magic_jax.vision.terrain_images`, the one of every world.
    """
    return terrain_images.terrain_image(name, seed, shape)


# ------------------------------------------------------------------------------------------ scene build

def _check_map(terrain_map, n_terrains: int) -> np.ndarray:
    tm = np.asarray(terrain_map)
    if tm.ndim != 2 or tm.size == 0:
        raise ValueError(f"terrain_map must be a non-empty 2-D array, got shape {tm.shape}")
    if not np.issubdtype(tm.dtype, np.integer):
        raise ValueError(f"terrain_map must hold integer terrain ids, got dtype {tm.dtype}")
    if tm.min() < 0 or tm.max() >= n_terrains:
        raise ValueError(f"terrain ids must be in [0, {n_terrains}), got range [{tm.min()}, {tm.max()}]")
    return tm.astype(np.int32)


def finish_scene(name, model, terrain_names, terrain_map, cell_size, origin, planes, start_pose,
                 encoder: Callable | None, image_seed: int, images: Sequence[str] | None) -> Scene:
    """The Scene of a compiled model (any vehicle asset) with its terrain map, images and feature map."""
    for n in terrain_names:
        if n not in TERRAINS:
            raise ValueError(f"unknown terrain {n!r}; expected one of {tuple(TERRAINS)}")
    if not cell_size > 0:
        raise ValueError(f"cell_size must be > 0, got {cell_size}")
    sources = tuple(terrain_names) if images is None else tuple(images)
    if isinstance(images, str) or len(sources) != len(terrain_names):
        raise ValueError(f"images must name one image per terrain {tuple(terrain_names)}, got {images!r}")
    tm = _check_map(terrain_map, len(terrain_names))
    images = {n: terrain_image(src, image_seed) for n, src in zip(terrain_names, sources)}
    encoder = default_encoder() if encoder is None else encoder
    fimgs = np.stack([np.asarray(encoder(images[n]), np.float32) for n in terrain_names])
    feats = np.asarray(build_feature_map(fimgs, tm, tm.shape), np.float32)
    return Scene(name=name, model=model, terrain_names=tuple(terrain_names), terrain_map=tm,
                 cell_size=float(cell_size), origin=np.asarray(origin, np.float64),
                 planes=np.asarray(planes, np.float64), images=images, feature_images=fimgs, feature_map=feats,
                 start_pose=np.asarray(start_pose, np.float64), encoder=encoder)


def patch_map(shape: tuple[int, int], n_terrains: int, seed: int = 0, blob_cells: float = 12.0) -> np.ndarray:
    """Random blobby patches of n_terrains terrain ids (argmax of smooth noise fields)."""
    rng = np.random.default_rng(seed)
    fields = np.stack([terrain_images.value_noise(rng, shape, blob_cells) for _ in range(n_terrains)])
    return np.argmax(fields, axis=0).astype(np.int32)


def flat_scene(terrain_map: np.ndarray | None = None,
               terrain_names: Sequence[str] = ("concrete", "grass", "sand", "ice"),
               cell_size: float = 0.25, origin: Sequence[float] | None = None,
               encoder: Callable | None = None, image_seed: int = 0, images: Sequence[str] | None = None) -> Scene:
    """Flat ground (the asset's floor plane). Default map: 20 m x 20 m of the first terrain, centred at 0.

    ``images`` says which image each terrain shows, one per ``terrain_names`` entry: a name of
    `magic_jax.vision.terrain_images.GENERATOR_NAMES` or a .png/.jpg/.jpeg file (default: each terrain's own).
    """
    model = mujoco.MjModel.from_xml_path(str(C.ASSET_PATH))
    if terrain_map is None:
        terrain_map = np.zeros((80, 80), np.int32)
    tm = np.asarray(terrain_map)
    if origin is None:
        origin = (-tm.shape[1] * cell_size / 2, -tm.shape[0] * cell_size / 2) if tm.ndim == 2 else (0.0, 0.0)
    planes = np.array([[0.0, 0.0, 1.0, 0.0]])
    return finish_scene("flat", model, tuple(terrain_names), terrain_map, cell_size, origin, planes,
                   (0.0, 0.0, 0.0), encoder, image_seed, images)


def _quat_z_to(n: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) rotating +z onto unit vector n."""
    axis = np.cross([0.0, 0.0, 1.0], n)
    s, c = np.linalg.norm(axis), n[2]
    if s < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    half = np.arctan2(s, c) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis / s])


def slopes_scene(cross_slope_deg: float = 12.0, grades_deg: Sequence[float] = (0.0, 5.0),
                 lengths: Sequence[float] = (6.0, 6.0), terrain_names: Sequence[str] = ("flagstone", "gravel"),
                 cell_size: float = 0.25, margin: float = 3.0, encoder: Callable | None = None,
                 image_seed: int = 0, images: Sequence[str] | None = None) -> Scene:
    """Slopes in a row along +x, starting at x = 0: slope k has its own surface (terrain k) and grade.

    Every slope is tilted across the path by ``cross_slope_deg`` (ground rises toward +y, so gravity pulls
    a vehicle driving along x down toward -y, the "slumping" of `sec:experiments_mars_slopes_JPL`), and
    rises along x by ``grades_deg[k]``. Grades must not decrease: the ground is then the upper envelope
    of the slope planes (a convex crease), which is what plane-wheel contacts compute without overlap.
    Equal consecutive grades share one plane. Default start pose: x = -1 m (on the first slope's plane,
    which extends before x = 0), heading +x. ``images``: as in `flat_scene`, one per slope.
    """
    grades, lengths = np.asarray(grades_deg, float), np.asarray(lengths, float)
    if not (len(grades) == len(lengths) == len(terrain_names) >= 1):
        raise ValueError("grades_deg, lengths and terrain_names must have one entry per slope")
    if np.any(lengths <= 0):
        raise ValueError(f"slope lengths must be > 0, got {lengths}")
    if np.any(np.diff(grades) < 0):
        raise ValueError(f"grades must not decrease along the row (convex ground), got {grades}")
    if not (0.0 <= cross_slope_deg < 45.0) or np.any(np.abs(grades) >= 45.0):
        raise ValueError("slope angles must be in [0, 45) degrees")
    tc = np.tan(np.radians(cross_slope_deg))
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    z0, planes = 0.0, []
    spec = mujoco.MjSpec.from_file(str(C.ASSET_PATH))
    template = spec.pairs[0]
    pair_kw = dict(condim=template.condim, friction=np.array(template.friction), solref=np.array(template.solref),
                   solimp=np.array(template.solimp))
    for p in list(spec.pairs):
        spec.delete(p)
    spec.delete(spec.geom(C.FLOOR_GEOM))
    for k, (g, x0, length) in enumerate(zip(grades, starts, lengths)):
        tg = np.tan(np.radians(g))
        # plane z = z0 + tg (x - x0) + tc y  ->  n ~ (-tg, -tc, 1), d = n . (x0, 0, z0)
        n = np.array([-tg, -tc, 1.0]) / np.sqrt(1 + tg * tg + tc * tc)
        if planes and np.allclose(n, planes[-1][:3]):
            z0 += tg * length
            continue
        d = float(n @ np.array([x0, 0.0, z0]))
        planes.append(np.concatenate([n, [d]]))
        xc = x0 + length / 2
        name = f"slope{len(planes) - 1}"
        spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[length / 2 + margin, 4.0, 0.05],
                                pos=[xc, 0.0, z0 + tg * length / 2], quat=_quat_z_to(n), contype=0,
                                conaffinity=0, rgba=[*TERRAINS[terrain_names[k]].rgb, 1.0])
        for w in C.WHEELS:
            spec.add_pair(name=f"{name}_{w}", geomname1=name, geomname2=w, **pair_kw)
        z0 += tg * length
    model = spec.compile()
    total = float(lengths.sum())
    width = 2 * margin + 2.0
    wm, hm = int(np.ceil((total + 2 * margin) / cell_size)), int(np.ceil(width / cell_size))
    origin = np.array([-margin, -width / 2])
    xc = origin[0] + (np.arange(wm) + 0.5) * cell_size
    col_terrain = np.clip(np.searchsorted(starts, xc, side="right") - 1, 0, len(lengths) - 1)
    terrain_map = np.broadcast_to(col_terrain, (hm, wm)).astype(np.int32)
    return finish_scene("slopes", model, tuple(terrain_names), terrain_map, cell_size, origin, np.array(planes),
                   (-1.0, 0.0, 0.0), encoder, image_seed, images)


def surface_height(planes: np.ndarray, xy) -> np.ndarray:
    """Ground height under xy: the upper envelope max_k (d_k - n_k,x x - n_k,y y) / n_k,z (numpy or jax)."""
    xy = np.asarray(xy, float)
    return np.max((planes[:, 3] - planes[:, 0] * xy[..., None, 0] - planes[:, 1] * xy[..., None, 1])
                  / planes[:, 2], axis=-1)
