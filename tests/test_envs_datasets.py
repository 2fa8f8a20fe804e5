"""Dataset readers on small videos, image folders and ROS1 / ROS2 bags written by the tests."""

import cv2
import numpy as np
import pytest

from torchrl_ratslam.envs import DatasetError, RosBagDataset, VideoOdometryDataset


def _frames(n=5, h=24, w=32):
    return [np.full((h, w), 40 * i + 20, np.uint8) for i in range(n)]


def _csv(path, rows, header="time,vtrans,vrot,x,y,th"):
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return path


def test_image_folder_and_csv(tmp_path):
    for i, f in enumerate(_frames()):
        cv2.imwrite(str(tmp_path / f"f{i:02d}.png"), f)
    rows = [(0.2 * i, 0.1 * i, -0.05 * i, i, 2 * i, 0.1) for i in range(5)]
    ds = VideoOdometryDataset(tmp_path, _csv(tmp_path / "odo.csv", rows))
    items = list(ds)
    assert len(ds) == 5 and len(items) == 5
    assert [it.image[0, 0] for it in items] == [20, 60, 100, 140, 180]  # lossless png, sorted by name
    assert items[0].dt == 0.0 and items[3].dt == pytest.approx(0.2)
    assert items[2].vtrans == pytest.approx(0.2) and items[4].vrot == pytest.approx(-0.2)
    assert items[3].pose == (3.0, 6.0, 0.1) and items[4].time == pytest.approx(0.8)
    rgb = next(iter(VideoOdometryDataset(tmp_path, tmp_path / "odo.csv", grayscale=False)))
    assert rgb.image.shape == (24, 32, 3)


def test_video_and_csv(tmp_path):
    video = tmp_path / "tour.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (32, 24))
    for f in _frames():
        wr.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    wr.release()
    ds = VideoOdometryDataset(video, _csv(tmp_path / "odo.csv", [(0.3, 0.0)] * 5, header="vtrans,vrot"))
    items = list(ds)
    assert len(items) == 5 and items[1].dt == pytest.approx(0.2)  # from the video's 5 fps
    assert abs(int(items[2].image.mean()) - 100) <= 3  # MJPG is lossy
    assert items[0].pose is None
    with pytest.raises(DatasetError, match="5 frames but the CSV 4 rows"):
        VideoOdometryDataset(video, _csv(tmp_path / "short.csv", [(0.3, 0.0)] * 4, header="vtrans,vrot"))


def test_bad_inputs(tmp_path):
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all")
    csv = _csv(tmp_path / "o.csv", [(0.1, 0.0)], header="vtrans,vrot")
    with pytest.raises(DatasetError, match="cannot be opened"):
        VideoOdometryDataset(bad, csv)
    with pytest.raises(DatasetError, match="lacks column"):
        VideoOdometryDataset(bad, _csv(tmp_path / "p.csv", [(0.1,)], header="speed"))
    with pytest.raises(ValueError, match="neither"):
        VideoOdometryDataset(tmp_path / "missing.avi", csv)


def _write_bag(path, ros1, compressed):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = store.types
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, ser = Writer(path), store.serialize_ros1
        header = lambda ns: T["std_msgs/msg/Header"](
            seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=""
        )  # noqa: E501
    else:
        from rosbags.rosbag2 import Writer

        writer, ser = Writer(path, version=9), store.serialize_cdr
        header = lambda ns: T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=""
        )  # noqa: E501
    img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    with writer:
        ci = writer.add_connection("/cam", img_type, typestore=store)
        co = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        geo = T["geometry_msgs/msg/Vector3"]
        for k in range(4):  # odometry at 0.0, 0.5, 1.0, 1.5 s with vtrans = 0.1 k
            ns = k * 500_000_000
            cov = np.zeros(36)
            pose = T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                covariance=cov,
            )
            twist = T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=geo(x=0.1 * k, y=0.0, z=0.0), angular=geo(x=0.0, y=0.0, z=0.2)
                ),
                covariance=cov,
            )
            msg = T["nav_msgs/msg/Odometry"](header=header(ns), child_frame_id="base", pose=pose, twist=twist)
            writer.write(co, ns, ser(msg, "nav_msgs/msg/Odometry"))
        for k, f in enumerate(_frames(3)):  # images at 0.25, 0.75, 1.25 s
            ns = 250_000_000 + k * 500_000_000
            if compressed:
                data = np.frombuffer(cv2.imencode(".png", f)[1].tobytes(), np.uint8)
                msg = T[img_type](header=header(ns), format="png", data=data)
            else:
                msg = T[img_type](
                    header=header(ns),
                    height=24,
                    width=32,
                    encoding="mono8",
                    is_bigendian=0,
                    step=32,
                    data=f.reshape(-1),
                )
            writer.write(ci, ns, ser(msg, img_type))


@pytest.mark.parametrize("ros1, compressed", [(False, False), (True, True)])
def test_rosbag_reader(tmp_path, ros1, compressed):
    path = tmp_path / ("data.bag" if ros1 else "data_bag")
    _write_bag(path, ros1, compressed)
    ds = RosBagDataset(path, "/cam", "/odom")
    items = list(ds)
    assert len(ds) == 3 and [int(it.image[0, 0]) for it in items] == [20, 60, 100]
    # each image takes the latest odometry at or before it: messages 0, 1, 2 -> vtrans 0.0, 0.1, 0.2
    assert [round(it.vtrans, 6) for it in items] == [0.0, 0.1, 0.2]
    assert items[0].vrot == pytest.approx(0.2) and items[0].dt == 0.0 and items[1].dt == pytest.approx(0.5)
    assert items[2].time == pytest.approx(1.25) and items[0].pose is None
    with pytest.raises(DatasetError, match="'/camera' not in bag"):
        RosBagDataset(path, "/camera", "/odom")
