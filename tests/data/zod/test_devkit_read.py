"""zod (the official devkit, 0.8.0) reads our simulated dataroots, and what `preprocess zod` wrote equals what
the devkit gives the reference's extractor: the compensated VLS-128 points, world_SE3_lidar poses and camera
times of every 4th front-camera frame, the splits, and the keyframe labels rebuilt from the devkit's boxes."""
import numpy as np
import pytest

from deltaflow.categories import CATEGORY_TO_INDEX
from deltaflow.data.h5io import open_log
from deltaflow.data.zod.categories import MOVABLE, av2_category
from deltaflow.data.zod.convert import ZodOptions
from deltaflow.data.zod.preprocess import preprocess_zod
from deltaflow.sim.zod_writer import simulate_zod

zod = pytest.importorskip("zod", reason="zod==0.8.0 (a test dependency) is not installed")
from zod import ZodSequences  # noqa: E402
from zod.constants import AnnotationProject, Lidar  # noqa: E402

SCANS = 8


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("zod_devkit")
    root, logs = simulate_zod(tmp / "root", 2, SCANS, seed=3, progress=False)
    summary = preprocess_zod(root, tmp / "h5", "mini", progress=False, options=ZodOptions(labels="keyframe"))
    assert summary.ok
    return ZodSequences(str(root), "mini", mp=False), tmp / "h5"


def _reference_frames(seq):
    """The reference's loop: every 4th (camera frame, closest scan) pair, the scan compensated to the camera
    time, the pose world_SE3_lidar there, the VLS-128's points only."""
    extrinsics = seq.calibration.lidars[Lidar.VELODYNE].extrinsics.transform
    for cnt, (camera_frame, _) in enumerate(seq.info.get_camera_lidar_map()):
        if cnt % 4:
            continue
        pcd = seq.get_compensated_lidar(camera_frame.time)
        pose = seq.ego_motion.get_poses(camera_frame.time.timestamp()) @ extrinsics
        keep = pcd.diode_idx < 128
        yield camera_frame.time.timestamp(), pcd.points[keep], pose, (pcd.timestamps - pcd.core_timestamp)[keep]


def test_splits_equal_the_devkit(street):
    devkit, h5 = street
    for split in ("train", "val"):
        assert {p.stem for p in (h5 / split).glob("*.h5")} == devkit.get_split(split)
    assert len(devkit.get_all_ids()) == 2


def test_points_poses_and_times_equal_the_devkit(street):
    devkit, h5 = street
    worst = {"points": 0.0, "pose": 0.0, "lidar_dt": 0.0}
    points = frames = 0
    for seq_id in sorted(devkit.get_all_ids()):
        seq = devkit[seq_id]
        split = "train" if seq_id in devkit.get_split("train") else "val"
        with open_log(h5 / split / f"{seq_id}.h5") as log:
            want = list(_reference_frames(seq))
            assert [int(k) for k in log.timestamps] == [round(t * 1e6) for t, *_ in want]
            for key, (_, p, pose, dt) in zip(log.timestamps, want):
                frame = log.read_frame(key)
                assert len(frame["lidar"]) == len(p) > 1000
                worst["points"] = max(worst["points"], float(np.abs(frame["lidar"] - p).max()))
                worst["pose"] = max(worst["pose"], float(np.abs(frame["pose"] - pose).max()))
                worst["lidar_dt"] = max(worst["lidar_dt"], float(np.abs(frame["lidar_dt"] - dt).max()))
                assert (frame["lidar_id"] == 0).all()
                points, frames = points + len(p), frames + 1
            t = seq.ego_motion.timestamps[1:-1]
            np.testing.assert_allclose(seq.oxts.get_poses(t), seq.ego_motion.get_poses(t), atol=1e-6)
    print(f"{frames} frames, {points:,} points: max |points - devkit| {worst['points']:.1e} m, "
          f"pose {worst['pose']:.1e}, lidar_dt {worst['lidar_dt']:.1e} s")
    assert frames == 2 * SCANS
    assert worst["points"] < 1e-5 and worst["pose"] < 1e-9 and worst["lidar_dt"] < 1e-6


def test_keyframe_labels_equal_the_devkit_boxes(street):
    """The keyframe pair: ego flow from the devkit's poses; each devkit box's points carry its AV2 class, its
    own instance, and are not valid for movable classes."""
    devkit, h5 = street
    boxes = box_points = movable = 0
    worst_flow = 0.0
    for seq_id in sorted(devkit.get_all_ids()):
        seq = devkit[seq_id]
        split = "train" if seq_id in devkit.get_split("train") else "val"
        frames = list(_reference_frames(seq))
        key = next(i for i, (t, *_) in enumerate(frames) if t == seq.info.keyframe_time.timestamp())
        with open_log(h5 / split / f"{seq_id}.h5") as log:
            labelled = [k for k in log.timestamps if "flow" in log.read_frame(k)]
            assert labelled == [log.timestamps[key]]
            frame = log.read_frame(log.timestamps[key])
        p = frame["lidar"].astype(np.float64)
        M = np.linalg.inv(frames[key + 1][2]) @ frames[key][2]
        worst_flow = max(worst_flow, float(np.abs(frame["flow"] - (p @ M[:3, :3].T + M[:3, 3] - p)).max()))
        seen = set()
        for obj in seq.get_annotation(AnnotationProject.OBJECT_DETECTION):
            b = obj.box3d
            local = (p - b.center) @ b.orientation.rotation_matrix
            inside = np.all(np.abs(local) <= 0.5 * b.size * [1.1, 1.1, 1.0], axis=1)
            if inside.sum() < 10:
                continue
            cat = CATEGORY_TO_INDEX[av2_category(obj.name, obj.object_type, obj.with_rider)]
            own = frame["flow_category_indices"][inside] == cat
            assert own.mean() > 0.95
            ids = set(frame["flow_instance_id"][inside][own].tolist())
            assert len(ids) == 1 and not ids & seen
            seen |= ids
            valid = frame["flow_is_valid"][inside][own]
            assert (not valid.any()) if obj.name in MOVABLE else valid.all()
            movable += obj.name in MOVABLE
            boxes, box_points = boxes + 1, box_points + int(inside.sum())
        outside = frame["flow_instance_id"] == 0
        assert frame["flow_is_valid"][outside].all() and (frame["flow_category_indices"][outside] == 0).all()
    print(f"{boxes} devkit boxes ({movable} of movable classes), {box_points:,} points in them; "
          f"max |flow - devkit ego flow| {worst_flow:.1e} m")
    assert boxes >= 3 and 0 < movable and worst_flow < 1e-5
