"""Reference (OpenSceneFlow) checkpoints: everything this package knows about them, in one module.

* Reading: a reference Lightning ``.ckpt`` keeps its resolved training config in
  ``hyper_parameters.cfg``; ``model_config_from_reference`` turns its ``model.target`` (and run cfg) into
  our model-config dict, per reference model (``TRANSLATORS``), noting the reference behaviours
  reproduced for those weights ("quirks"). deltaflow/models/checkpoint.py calls it for such files.
* The ego-motion note of a reference checkpoint's load report (``ego_note``).
* The configurations of the published checkpoints (``PUBLISHED``), so that a preset can say which released
  weights it matches (``deltaflow info``). The weights themselves are not bundled: load the downloaded
  ``.ckpt`` with ``deltaflow.load(path)``.

Every translator raises ValueError for a config it cannot use (the caller names the file).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from deltaflow.models.blocks.pillars import PILLAR_CHANNELS
from deltaflow.models.config import GridConfig
from deltaflow.models.networks.deflow import DeFlowConfig
from deltaflow.models.networks.deflowpp import DeFlowPPConfig
from deltaflow.models.networks.deltaflow import UNET_DOWNSAMPLE
from deltaflow.models.networks.fastflow3d import FastFlow3DConfig
from deltaflow.models.networks.ssf import SSFConfig
from deltaflow.models.networks.voteflow import VOLUME_CHANNELS, VoteFlowConfig

# The reference ΔFlow/Flow4D constructors' defaults, used when a checkpoint's config leaves them out.
REFERENCE_VOXEL_SIZE = (0.2, 0.2, 0.2)
REFERENCE_RANGE = (-51.2, -51.2, -2.2, 51.2, 51.2, 4.2)
# The reference's Flow4D constructor default; its config files never pass grid_feature_size.
REFERENCE_FLOW4D_GRID = (512, 512, 32)

REFERENCE_EGO_NOTE = ("ego motion in the reference's float32 arithmetic (ego_precision='reference'): its flow on "
                      "every point, voxel assignments included")
FLOAT64_EGO_NOTE = ("ego motion in float64 (ego_precision='float64'): differs from the reference's float32 by up to "
                    "~3e-5 m, and a point that float32 puts in the neighbouring voxel gets a different residual; "
                    "load with ego_precision='reference' to reproduce the reference on every point")


def ego_note(ego_precision: str) -> str:
    """The load report's note on how a reference checkpoint's ego motion is computed."""
    return REFERENCE_EGO_NOTE if ego_precision == "reference" else FLOAT64_EGO_NOTE


# ----------------------------------------------------------------------------- reading

def model_config_from_reference(cfg: dict[str, Any], quirks: list[str]) -> tuple[str, dict[str, Any]]:
    """(reference model name, our model-config dict) from a reference ``hyper_parameters.cfg``; notes on
    reference behaviours reproduced for these weights are appended to ``quirks``."""
    model = cfg.get("model") or {}
    target = dict(model.get("target") or {})
    name = str(model.get("name", "")).lower()
    if not target:
        raise ValueError("hyper_parameters.cfg.model.target is missing: cannot rebuild the model")
    translate = TRANSLATORS.get(name)
    if translate is None:
        raise ValueError(f"reference model {name!r} is not supported by this loader")
    return name, translate(target, cfg, quirks)


def reference_grid_fields(target: dict, cfg: dict) -> dict:
    """``voxel_size`` and ``point_cloud_range`` of a reference ``cfg.model.target``: the target's, else the
    run cfg's, else the reference constructor's defaults."""
    return {"voxel_size": list(target.get("voxel_size", cfg.get("voxel_size", REFERENCE_VOXEL_SIZE))),
            "point_cloud_range": list(target.get("point_cloud_range", cfg.get("point_cloud_range", REFERENCE_RANGE)))}


def check_reference_grid(grid_feature_size, fields: dict) -> tuple[int, int, int]:
    """Our grid (cells on x, y, z) of ``fields``; a ValueError when the reference's ``grid_feature_size``,
    which sizes its sparse tensor whatever the range, disagrees with it."""
    ours = GridConfig(**fields).grid_size
    if grid_feature_size is not None and tuple(int(g) for g in grid_feature_size) != tuple(ours):
        raise ValueError(f"grid_feature_size {list(grid_feature_size)} disagrees with range/voxel size (grid "
                         f"{list(ours)}): the reference model would index outside its own sparse tensor")
    return ours


def deltaflow_from_reference(target: dict[str, Any], cfg: dict[str, Any], quirks: list[str]) -> dict[str, Any]:
    """``src.models.DeltaFlow``."""
    out = {
        "name": "deltaflow",
        **reference_grid_fields(target, cfg),
        "num_frames": target.get("num_frames", cfg.get("num_frames", 2)),
        "planes": target.get("planes", [16, 32, 64, 128, 256, 256, 128, 64, 32, 16]),
        "num_layer": target.get("num_layer", [2] * 9),
        "decay_factor": target.get("decay_factor", 1.0),
    }
    option = str(target.get("decoder_option", "default"))
    out["decoder"] = "gru" if option == "deflow" else "mlp"
    if option not in ("default", "deflow"):
        quirks.append(f"decoder_option {option!r}: the reference builds its MLP head (Point_head) for every "
                      f"option but 'deflow', and so does this loader")
    ours = check_reference_grid(target.get("grid_feature_size"), reference_grid_fields(target, cfg))
    odd = [axis for axis, n in zip("xyz", ours) if n % UNET_DOWNSAMPLE]
    if odd:
        out["allow_indivisible_grid"] = True
        quirks.append(
            f"grid {'×'.join(map(str, ours))}: {', '.join(odd)} not divisible by {UNET_DOWNSAMPLE}; reproduced with "
            f"the reference's (spconv's) rule: at a level of odd size the stride-2 conv has no output for the "
            f"last slab of sites, which get zero features back from the inverse conv")
    return out


def flow4d_from_reference(target: dict[str, Any], cfg: dict[str, Any], quirks: list[str]) -> dict[str, Any]:
    """``src.models.Flow4D``."""
    fields = reference_grid_fields(target, cfg)
    given = target.get("grid_feature_size")
    if not given:
        quirks.append(f"grid_feature_size absent: the reference constructor's default "
                      f"{'×'.join(map(str, REFERENCE_FLOW4D_GRID))} applies")
    check_reference_grid(given or REFERENCE_FLOW4D_GRID, fields)
    return {"name": "flow4d", **fields, "num_frames": target.get("num_frames", cfg.get("num_frames", 5))}


def pillar_grid_fields(config_cls: type, target: dict, cfg: dict, quirks: list[str]) -> dict:
    """voxel_size / point_cloud_range of a reference pillar model's ``cfg.model.target`` (falling back to
    the top-level cfg, then to our defaults, which are the reference constructor's), checked by
    ``config_cls`` (FastFlow3D's or DeFlow's config).

    ``grid_feature_size`` comes in two forms: the constructor's two entries, the pseudo-image as
    (rows = y, columns = x), and the three that the reference trainer writes for every model, cells
    per axis (x, y, z) — ``[512, 512, 1]`` for pillars."""
    out = {}
    for key in ("voxel_size", "point_cloud_range"):
        value = target.get(key, cfg.get(key))
        if value is not None:
            out[key] = list(value)
    grid = target.get("grid_feature_size")
    if grid is None:
        return out
    grid = tuple(int(g) for g in grid)
    nx, ny, nz = config_cls.model_validate(out).grid_size
    if len(grid) == 2:
        if grid != (ny, nx):
            raise ValueError(f"grid_feature_size {list(grid)} disagrees with range/voxel size "
                             f"(pseudo-image {ny}×{nx}, rows = y)")
    elif len(grid) == 3:
        if grid != (nx, ny, nz):
            raise ValueError(f"grid_feature_size {list(grid)} disagrees with range/voxel size "
                             f"(cells {[nx, ny, nz]} on x, y, z)")
        if nx != ny:
            raise ValueError(f"grid_feature_size {list(grid)}: the reference trainer lists cells as (x, y, z) "
                             f"but its pillar scatter reads the first two as (rows, columns), so on a "
                             f"non-square grid these weights were trained on a transposed pseudo-image; "
                             f"not supported")
        quirks.append(f"grid_feature_size {list(grid)}: the reference trainer's three-entry form (cells on x, y, "
                      f"z); read as the {ny}×{nx} pseudo-image")
    else:
        raise ValueError(f"grid_feature_size {list(grid)} must have 2 (pseudo-image) or 3 (cells on x, y, z) "
                         f"entries")
    return out


def fastflow3d_from_reference(target: dict, cfg: dict, quirks: list[str]) -> dict:
    """``src.models.FastFlow3D``."""
    return {"name": "fastflow3d", **pillar_grid_fields(FastFlow3DConfig, target, cfg, quirks)}


def deflow_from_reference(target: dict, cfg: dict, quirks: list[str]) -> dict:
    """``src.models.DeFlow`` (``decoder_option: linear`` is FastFlow3D)."""
    option = target.get("decoder_option", "gru")
    if option == "linear":
        quirks.append("DeFlow with decoder_option 'linear': the reference's FastFlow3D head")
        return fastflow3d_from_reference(target, cfg, quirks)
    if option != "gru":
        raise ValueError(f"unknown reference DeFlow decoder_option {option!r} (expected gru or linear)")
    return {"name": "deflow", **pillar_grid_fields(DeFlowConfig, target, cfg, quirks),
            "num_iters": int(target.get("num_iters", 4))}


def deflowpp_from_reference(target: dict, cfg: dict, quirks: list[str]) -> dict:
    """``src.models.DeFlowPP`` (SeFlow++'s network; three frames, GRU head only)."""
    option = target.get("decoder_option", "gru")
    if option != "gru":
        raise ValueError(f"reference DeFlowPP decoder_option {option!r}: only 'gru' runs in the reference (its "
                         f"'linear' builds the two-frame head and fails), and only it is supported")
    n = int(target.get("num_frames", 3))
    if n != 3:
        raise ValueError(f"reference DeFlowPP num_frames {n}: the model takes exactly 3 frames (it asserts it)")
    return {"name": "deflowpp", **pillar_grid_fields(DeFlowPPConfig, target, cfg, quirks),
            "num_iters": int(target.get("num_iters", 2)), "num_frames": 3}


def ssf_from_reference(target: dict, cfg: dict, quirks: list[str]) -> dict:
    """``src.models.SSF``: its constructor reads only ``model.target`` (``ssf.yaml`` sets its own voxel size),
    with the constructor's defaults (= ours) for what is left out.

    ``grid_feature_size`` is written by the reference trainer from the *global* voxel size and range, and the
    model's sparse tensor is ``grid_feature_size[::-1]`` (z, y, x) whatever its own voxeliser does: x, y must
    agree with the model's grid (else the reference's sparse tensor does not match its voxels); a different z
    changes nothing on a one-cell-high grid (every site has z = 0, which is all a 3×3×3 kernel with stride 2
    and padding 1 ever reaches), and is noted."""
    for key, only in (("backbone_option", "simplesparse_unet"), ("decoder_option", "linear")):
        value = target.get(key, only)
        if value != only:
            raise ValueError(f"reference SSF {key} {value!r}: only {only!r} is supported")
    fields = {key: list(target[key]) for key in ("voxel_size", "point_cloud_range") if key in target}
    nx, ny, nz = SSFConfig.model_validate(fields).grid_size
    grid = target.get("grid_feature_size")
    if grid is None or len(grid) != 3:
        raise ValueError(f"reference SSF grid_feature_size {grid}: the model needs the trainer's three entries "
                         f"(cells on x, y, z; its sparse shape is their reverse); the constructor's two-entry "
                         f"default gives a 2-D sparse shape that its 3-D convs cannot run on")
    gx, gy, gz = (int(g) for g in grid)
    if (gx, gy) != (nx, ny) or (gz != nz and nz != 1):
        raise ValueError(f"grid_feature_size {list(grid)} (from the run's global voxel size and range) disagrees "
                         f"with SSF's own voxel grid {[nx, ny, nz]} (its voxel_size {fields.get('voxel_size')}): "
                         f"the reference's sparse tensor does not match its voxels")
    if gz != nz:
        quirks.append(f"grid_feature_size {list(grid)}: z from the run's global voxel size, not SSF's {nz} cell; "
                      f"no effect on a one-cell-high grid")
    return {"name": "ssf", **fields, "num_frames": 2}


# ``src.models.VoteFlow`` constructor argument → our VoteFlowConfig field.
VOTEFLOW_FIELDS = {"using_voting": "use_voting", "m": "src_neighbours", "n": "dst_candidates",
                   "use_ball_query": "use_ball_query", "nframes": "vote_range_frames",
                   "decoder_layers": "decoder_layers", "vol_conv_hidden_dim": "vol_conv_hidden_dim"}
# Constructor arguments that fix what the U-Net already is (it asserts 32 input channels and gives 64).
VOTEFLOW_FIXED = {"input_channels": PILLAR_CHANNELS, "output_channels": VOLUME_CHANNELS}


def voteflow_from_reference(target: dict, cfg: dict, quirks: list[str]) -> dict:
    """``src.models.VoteFlow``. Its constructor swallows unknown keyword arguments (``**kwargs``): keys of the
    upstream VoteFlow config it never reads (``decoder``, ``use_bn_in_vol``, ``use_separate_feats_voting``…)
    are noted, not used. A key left out takes our default, the constructor default of OpenSceneFlow's
    ``conf/model/voteflow.yaml`` (m 8, n 128, decoder_layers 1: its older constructor defaults n 64 /
    decoder_layers 1, the newer 128 / 4; a wrong decoder_layers fails the strict load by name)."""
    for key, want in VOTEFLOW_FIXED.items():
        if key in target and int(target[key]) != want:
            raise ValueError(f"reference VoteFlow {key} {target[key]}: only {want} is supported (the FastFlow3D "
                             f"U-Net takes 32 channels per frame and gives 64)")
    out = pillar_grid_fields(VoteFlowConfig, target, cfg, quirks)
    for ref_key, ours in VOTEFLOW_FIELDS.items():
        if ref_key in target:
            out[ours] = target[ref_key]
    missing = [k for k in ("m", "n", "decoder_layers") if k not in target]
    if missing:
        quirks.append(f"VoteFlow {', '.join(missing)} not in the checkpoint's cfg: taken as "
                      f"conf/model/voteflow.yaml's (m 8, n 128, decoder_layers 1)")
    known = set(VOTEFLOW_FIELDS) | set(VOTEFLOW_FIXED) | {"_target_", "voxel_size", "point_cloud_range",
                                                          "grid_feature_size"}
    ignored = sorted(set(target) - known)
    if ignored:
        quirks.append(f"VoteFlow cfg keys {ignored}: not read by the reference constructor (**kwargs), ignored")
    return {"name": "voteflow", **out, "num_frames": 2}


# The reference's model name (``cfg.model.name``, lower case) → its translator.
TRANSLATORS: dict[str, Callable[[dict, dict, list[str]], dict]] = {
    "deltaflow": deltaflow_from_reference,
    "flow4d": flow4d_from_reference,
    "deflow": deflow_from_reference,
    "deflowpp": deflowpp_from_reference,
    "fastflow3d": fastflow3d_from_reference,
    "ssf": ssf_from_reference,
    "voteflow": voteflow_from_reference,
}


# ----------------------------------------------------------------------------- published checkpoints

@dataclass(frozen=True)
class PublishedConfig:
    name: str
    fields: dict[str, Any]     # model-config fields that define it (everything else may differ)


PUBLISHED = [
    PublishedConfig("DeltaFlow AV2 leaderboard (5 frames, 0.15 m voxels, 512×512×40)", {
        "name": "deltaflow", "voxel_size": (0.15, 0.15, 0.15), "point_cloud_range": (-38.4, -38.4, -3.0, 38.4, 38.4, 3.0),
        "num_frames": 5, "decay_factor": 0.4, "planes": (16, 32, 64, 128, 256, 256, 128, 64, 32, 16),
        "num_layer": (2,) * 9, "decoder": "mlp"}),
    PublishedConfig("DeltaFlow local grid (the paper's Waymo runs and ablations; 5 frames, 0.2 m, 512×512×32)", {
        "name": "deltaflow", "voxel_size": (0.2, 0.2, 0.2), "point_cloud_range": (-51.2, -51.2, -3.2, 51.2, 51.2, 3.2),
        "num_frames": 5, "decay_factor": 0.4, "planes": (16, 32, 64, 128, 256, 256, 128, 64, 32, 16),
        "num_layer": (2,) * 9, "decoder": "mlp"}),
    PublishedConfig("Flow4D AV2 (5 frames, 0.2 m, 512×512×32)", {
        "name": "flow4d", "voxel_size": (0.2, 0.2, 0.2), "point_cloud_range": (-51.2, -51.2, -3.2, 51.2, 51.2, 3.2),
        "num_frames": 5, "model_size": 16}),
    PublishedConfig("DeFlow / SeFlow AV2 (2 frames, 0.2 m pillars, 512×512, GRU ×4)", {
        "name": "deflow", "voxel_size": (0.2, 0.2, 6.0), "point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
        "num_frames": 2, "num_iters": 4}),
    PublishedConfig("SSF AV2 leaderboard (2 frames, 0.2 m pillars, ±51.2 m, 512×512×1)", {
        "name": "ssf", "voxel_size": (0.2, 0.2, 6.0), "point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
        "num_frames": 2}),
    PublishedConfig("VoteFlow AV2 (voteflow_best.ckpt: 2 frames, 0.2 m pillars, 512×512, m 8, n 128)", {
        "name": "voteflow", "voxel_size": (0.2, 0.2, 6.0), "point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
        "num_frames": 2, "src_neighbours": 8, "dst_candidates": 128, "use_voting": True, "use_ball_query": False,
        "vote_range_frames": 1}),
    PublishedConfig("FastFlow3D / ZeroFlow AV2 (2 frames, 0.2 m pillars, 512×512)", {
        "name": "fastflow3d", "voxel_size": (0.2, 0.2, 6.0), "point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
        "num_frames": 2}),
]


def published_matches(config) -> list[str]:
    """Names of the published reference checkpoint configurations that ``config`` (a model config) equals."""
    def same(a, b) -> bool:
        if isinstance(b, tuple):
            return isinstance(a, (tuple, list)) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        if isinstance(b, float):
            return isinstance(a, (int, float)) and abs(a - b) < 1e-9
        return a == b

    return [p.name for p in PUBLISHED if all(same(getattr(config, k, None), v) for k, v in p.fields.items())]
