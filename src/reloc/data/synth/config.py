"""Configuration of the rendered benchmark (mirrored by ``conf/synth/default.yaml``).

``SynthConfig`` is the one schema: it is registered in Hydra's ConfigStore as ``synth/schema``, which every
``conf/synth/*.yaml`` extends, so a mistyped key or a value of the wrong type (``data.synth.widht=3``,
``synth.fps=fast``) stops at composition naming the key. ``SynthConfig.coerce`` gives the same checks to the
dataclass itself, a plain dict or a ``DictConfig`` (missing keys take the defaults), then checks the values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from reloc.common.config import to_plain

__all__ = [
    "CONDITIONS",
    "GENERATOR_VERSION",
    "RoomConfig",
    "MotionConfig",
    "SensorConfig",
    "NightConfig",
    "FastConfig",
    "DynamicConfig",
    "BlocksConfig",
    "SynthConfig",
]

#: bump when the generator's output for a given config changes (it is part of the cache hash)
GENERATOR_VERSION = "1.0"

#: the capture conditions of the paper's Table IV
CONDITIONS = ("normal", "night", "fast", "dynamic")


@dataclass
class RoomConfig:
    """Procedural box room (``scene: room``)."""

    size_min: list[float] = field(default_factory=lambda: [4.0, 3.5, 2.5])
    size_max: list[float] = field(default_factory=lambda: [5.5, 4.5, 2.9])
    furniture: int = 9
    posters_per_wall: list[int] = field(default_factory=lambda: [1, 3])
    lights: int = 3
    ambient: float = 0.3
    texels_per_metre: int = 128


@dataclass
class MotionConfig:
    """Hand-held camera paths through the procedural room."""

    waypoint_interval: float = 1.0
    region: list[float] = field(default_factory=lambda: [1.6, 1.2])
    radius: list[float] = field(default_factory=lambda: [0.3, 1.0])
    wall_margin: float = 0.9
    height: list[float] = field(default_factory=lambda: [1.15, 1.7])
    turn_rate_deg: float = 45.0
    yaw_jitter_deg: float = 20.0
    pitch_mean_deg: float = -12.0
    pitch_std_deg: float = 12.0
    roll_std_deg: float = 3.0
    shake_translation: float = 0.002
    shake_rotation_deg: float = 0.25
    shake_frequency: list[float] = field(default_factory=lambda: [1.5, 7.0])


@dataclass
class SensorConfig:
    """Kinect-like depth and a simple colour-camera pipeline."""

    min_depth: float = 0.4
    max_depth: float = 6.0
    depth_noise: bool = True
    sigma_base: float = 0.0012
    sigma_quad: float = 0.0019
    sigma_z0: float = 0.4
    sigma_angle: float = 0.0001
    grazing_deg: float = 78.0
    edge_relative: float = 0.04
    edge_width: int = 1
    dropout: float = 0.001
    color_noise: bool = True
    full_well: float = 4000.0
    read_noise: float = 2.5
    adc_bits: int = 10
    exposure: float = 1.0
    blur_sigma: float = 0.5


@dataclass
class NightConfig:
    """Very low light: less radiance, more gain, same depth."""

    light: float = 0.015
    gain: float = 3.0


@dataclass
class FastConfig:
    """Fast camera motion: motion blur over the exposure, degraded depth."""

    speed: float = 3.0
    exposure: float = 0.5
    subframes: int = 8
    depth_disagreement: float = 0.05
    depth_noise_scale: float = 2.0


@dataclass
class DynamicConfig:
    """People walking through the camera's view."""

    people: int = 3
    speed: list[float] = field(default_factory=lambda: [0.6, 1.3])
    distance: list[float] = field(default_factory=lambda: [1.3, 2.6])
    height: list[float] = field(default_factory=lambda: [1.55, 1.9])


@dataclass
class BlocksConfig:
    """How a mesh scene's trajectory file is cut into train/val/test sequences."""

    size: int = 100
    holdout_every: int = 4
    gap: int = 10
    stride: int = 1


@dataclass
class SynthConfig:
    """Everything that determines a rendered benchmark (see ``conf/synth/default.yaml``)."""

    scene: str = "room"
    name: str = "room"
    seed: int = 0
    width: int = 320
    height: int = 240
    fx: float = 292.5
    fy: float = 292.5
    cx: float = 160.0
    cy: float = 120.0
    fps: float = 30.0
    train_sequences: int = 2
    frames_per_sequence: int = 200
    val_sequences: int = 1
    val_frames: int = 100
    test_frames: int = 100
    test_sequences: int = 1
    conditions: list[str] = field(default_factory=lambda: list(CONDITIONS))
    mesh: Optional[str] = None  # typing.Optional: OmegaConf does not read X | None
    trajectory: Optional[str] = None
    mesh_gamma: float = 1.0
    room: RoomConfig = field(default_factory=RoomConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    night: NightConfig = field(default_factory=NightConfig)
    fast: FastConfig = field(default_factory=FastConfig)
    dynamic: DynamicConfig = field(default_factory=DynamicConfig)
    blocks: BlocksConfig = field(default_factory=BlocksConfig)

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def coerce(cls, cfg: Any) -> SynthConfig:
        """A validated ``SynthConfig`` from a ``SynthConfig``, dict or ``DictConfig`` (``None``: the defaults)."""
        if isinstance(cfg, SynthConfig):
            cfg = dataclasses.asdict(cfg)
        if cfg is not None and not (isinstance(cfg, dict) or OmegaConf.is_dict(cfg)):
            raise TypeError(f"synth config: expected a mapping, got {type(cfg).__name__}")
        try:
            data = to_plain(OmegaConf.create(cfg or {}))  # a typed node may hold an added key
            out = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), data))
        except OmegaConfBaseException as e:  # unknown key, wrong type: one line naming the key
            raise ValueError(f"synth.{e.full_key}: {e.msg.splitlines()[0]}" if getattr(e, "full_key", None)
                             else f"synth config: {e}") from None
        out.validate()
        return out

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # -- derived ----------------------------------------------------------------------------
    @property
    def K(self) -> list[list[float]]:
        """The 3x3 pinhole intrinsics (colour and depth are registered: one camera)."""
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]

    def config_hash(self) -> str:
        """Short hash of everything that determines the output (input files by content)."""
        d = self.to_dict()
        for key in ("mesh", "trajectory"):
            if d[key] is not None and self.scene == "mesh":
                d[key] = _file_digest(Path(d[key]).expanduser(), key)
            else:
                d[key] = None
        blob = json.dumps({"version": GENERATOR_VERSION, "config": d}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:8]

    def folder_name(self) -> str:
        """``<name>-<hash>``: the scene folder of this config."""
        return f"{self.name}-{self.config_hash()}"

    # -- validation -------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the offending key when the config cannot work."""
        _fail_if(self.scene not in ("room", "mesh"), f"synth.scene must be 'room' or 'mesh', got {self.scene!r}")
        _fail_if(not self.name or any(c in self.name for c in "/\\") or self.name.startswith("."),
                 f"synth.name must be a plain folder name, got {self.name!r}")
        _positive(self, "width", "height", "fx", "fy", "fps")
        if self.scene == "room":
            _positive(self, "frames_per_sequence", "train_sequences")
        for key in ("val_sequences", "test_sequences"):
            _fail_if(getattr(self, key) < 0, f"synth.{key} must be >= 0, got {getattr(self, key)!r}")
        if self.val_sequences:
            _positive(self, "val_frames")
        if self.test_sequences and self.conditions:
            _positive(self, "test_frames")
        bad = [c for c in self.conditions if c not in CONDITIONS]
        _fail_if(bad, f"synth.conditions: unknown condition(s) {bad}; known: {list(CONDITIONS)}")
        _fail_if(len(set(self.conditions)) != len(self.conditions),
                 f"synth.conditions lists a condition twice: {self.conditions}")
        for key in ("mesh", "trajectory"):  # required by mesh scenes
            _fail_if(self.scene == "mesh" and getattr(self, key) in (None, ""),
                     f"synth.{key} is required for scene=mesh (e.g. python -m reloc.data.synth synth=replica "
                     "synth.mesh=/path/office0_mesh.ply synth.trajectory=/path/traj.txt)")
        _fail_if(self.mesh_gamma <= 0, f"synth.mesh_gamma must be > 0, got {self.mesh_gamma}")
        r = self.room
        for key in ("size_min", "size_max"):
            v = getattr(r, key)
            _fail_if(len(v) != 3 or min(v) <= 0,
                     f"synth.room.{key} must be 3 positive lengths (x, y, height) in metres, got {v}")
        _fail_if(any(a > b for a, b in zip(r.size_min, r.size_max)),
                 f"synth.room.size_min {r.size_min} exceeds size_max {r.size_max}")
        _pair(r.posters_per_wall, "room.posters_per_wall", lo=0)
        _fail_if(r.texels_per_metre < 8, f"synth.room.texels_per_metre must be >= 8, got {r.texels_per_metre}")
        m = self.motion
        _fail_if(self.scene == "room" and 2 * m.wall_margin >= min(r.size_min[:2]),
                 f"synth.motion.wall_margin={m.wall_margin} leaves no free space in a room as small as {r.size_min[:2]} m")
        _fail_if(len(m.region) != 2 or min(m.region) <= 0,
                 f"synth.motion.region must be two positive lengths (x, y) in metres, got {m.region}")
        _pair(m.height, "motion.height", lo=0.0)
        _fail_if(self.scene == "room" and m.height[1] >= r.size_min[2],
                 f"synth.motion.height {m.height} reaches the ceiling (room height >= {r.size_min[2]})")
        _pair(m.shake_frequency, "motion.shake_frequency", lo=0.0)
        _pair(m.radius, "motion.radius", lo=0.0)
        _fail_if(m.waypoint_interval <= 0 or m.turn_rate_deg < 0 or m.yaw_jitter_deg < 0,
                 "synth.motion needs waypoint_interval > 0, turn_rate_deg >= 0 and yaw_jitter_deg >= 0")
        s = self.sensor
        _fail_if(not 0 < s.min_depth < s.max_depth <= 65.0,
                 f"synth.sensor needs 0 < min_depth < max_depth <= 65 m (uint16 millimetres), got {s.min_depth}, {s.max_depth}")
        _fail_if(not 0 < s.grazing_deg <= 90, f"synth.sensor.grazing_deg must be in (0, 90], got {s.grazing_deg}")
        _fail_if(not 0 <= s.dropout < 1, f"synth.sensor.dropout must be in [0, 1), got {s.dropout}")
        _fail_if(s.full_well <= 0 or s.read_noise < 0 or not 1 <= s.adc_bits <= 16 or s.exposure <= 0,
                 "synth.sensor needs full_well > 0, read_noise >= 0, 1 <= adc_bits <= 16, exposure > 0")
        _fail_if(self.night.light <= 0 or self.night.gain <= 0, "synth.night.light and synth.night.gain must be > 0")
        f = self.fast
        _fail_if(f.speed <= 0 or not 0 <= f.exposure <= 1 or f.subframes < 1,
                 "synth.fast needs speed > 0, 0 <= exposure <= 1 and subframes >= 1")
        _fail_if(self.dynamic.people < 0, f"synth.dynamic.people must be >= 0, got {self.dynamic.people}")
        for key in ("speed", "distance", "height"):
            _pair(getattr(self.dynamic, key), f"dynamic.{key}", lo=0.0)
        b = self.blocks
        _fail_if(b.size < 1 or b.holdout_every < 2 or b.stride < 1 or not 0 <= 2 * b.gap < b.size,
                 "synth.blocks needs size >= 1, holdout_every >= 2, stride >= 1 and 0 <= gap < size/2")


# -- helpers ------------------------------------------------------------------------------------
def _fail_if(bad: Any, message: str) -> None:
    if bad:
        raise ValueError(message)


def _positive(cfg: Any, *keys: str) -> None:
    for k in keys:
        v = getattr(cfg, k)
        _fail_if(not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0), f"synth.{k} must be > 0, got {v!r}")


def _pair(v: list, where: str, lo: float) -> None:
    _fail_if(len(v) != 2 or v[0] > v[1] or v[0] < lo, f"synth.{where} must be a range [min, max] with {lo} <= min <= max, got {v}")


def _file_digest(path: Path, key: str) -> str:
    if not path.is_file():
        raise FileNotFoundError(f"synth.{key}: file {path} does not exist")
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


ConfigStore.instance().store(group="synth", name="schema", node=SynthConfig)
