"""The official tools' read of a raw input, timed: run with the python that has the tool (imports
nothing from deltaflow). Prints one JSON line: frames, wall seconds, what was read.

    python official_read_speed.py av2 RAW_DIR          # main .venv: av2's SceneFlowDataloader (sweeps, poses,
                                                       # annotations → flow labels and map ground), every pair
    python official_read_speed.py nuscenes DATAROOT    # .venv-nuscenes: every LIDAR_TOP sweep
                                                       # (LidarPointCloud.from_file) and its get_boxes
    python official_read_speed.py waymo RAW_DIR        # .venv-waymo: Frame protos, TOP range images → points
                                                       # (tests/data/waymo/official_judge.py's conversion)
"""
import json
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def av2(raw: Path) -> tuple[int, str]:
    from av2.torch.data_loaders.scene_flow import SceneFlowDataloader

    with tempfile.TemporaryDirectory() as t:    # the loader wants ROOT/<dataset>/sensor/<split>/<log>
        (Path(t) / "sim" / "sensor").mkdir(parents=True)
        (Path(t) / "sim" / "sensor" / "val").symlink_to(raw.resolve())
        loader = SceneFlowDataloader(t, "sim", "val")
        for i in range(len(loader)):
            loader[i]
        return len(loader), "av2 SceneFlowDataloader: sweep pair, poses, flow labels, map ground"


def nuscenes(root: Path) -> tuple[int, str]:
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud

    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    n = 0
    for scene in nusc.scene:
        token = nusc.get("sample", scene["first_sample_token"])["data"]["LIDAR_TOP"]
        while token:
            sd = nusc.get("sample_data", token)
            LidarPointCloud.from_file(nusc.get_sample_data_path(token))
            nusc.get_boxes(token)
            token = sd["next"]
            n += 1
    return n, "nuscenes-devkit: LIDAR_TOP sweeps (20 Hz) + get_boxes"


def waymo(raw: Path) -> tuple[int, str]:
    sys.path.insert(0, str(HERE.parent / "tests" / "data" / "waymo"))
    from official_judge import matrix, records, top_points
    from waymo_open_dataset import dataset_pb2

    n = 0
    for path in sorted(raw.glob("*.tfrecord")):
        for data in records(path):
            frame = dataset_pb2.Frame()
            frame.ParseFromString(data)
            laser = [x for x in frame.lasers if x.name == dataset_pb2.LaserName.TOP][0]
            top_points(frame, matrix(laser.ri_return1.range_image_compressed),
                       matrix(laser.ri_return1.range_image_pose_compressed))
            matrix(laser.ri_return1.range_image_flow_compressed)
            n += 1
    return n, "waymo_open_dataset protos: TOP range image → points (official formulas in numpy)"


if __name__ == "__main__":
    t = time.perf_counter()
    frames, what = {"av2": av2, "nuscenes": nuscenes, "waymo": waymo}[sys.argv[1]](Path(sys.argv[2]))
    print(json.dumps({"frames": frames, "wall_s": time.perf_counter() - t, "what": what}))
