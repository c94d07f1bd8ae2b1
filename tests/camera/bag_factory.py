"""Recordings for tests, written the way a lab records them: simulated RealSense-style frames (and, if
asked, the PSM's CRTK state) in a ROS 1 bag, a ROS 2 bag folder or a ROS 2 MCAP file with rosbags'
writers, or the same frames as a folder of numbered PNGs with ``camera.json``."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from bro_console.camera.bag_frames import REALSENSE_CAMERA_TOPIC, REALSENSE_DEPTH_TOPIC, REALSENSE_INFO_TOPIC
from bro_console.robot.transport import pose_to_xyz_quat

IMAGE_TYPES = {REALSENSE_CAMERA_TOPIC: "sensor_msgs/msg/Image", REALSENSE_DEPTH_TOPIC: "sensor_msgs/msg/Image",
               REALSENSE_INFO_TOPIC: "sensor_msgs/msg/CameraInfo"}
PSM_TYPES = {"/PSM1/measured_js": "sensor_msgs/msg/JointState", "/PSM1/jaw/measured_js": "sensor_msgs/msg/JointState",
             "/PSM1/measured_cp": "geometry_msgs/msg/PoseStamped"}


def _header(store, stamp_s, frame_id, ros1):
    Header = store.types["std_msgs/msg/Header"]
    sec = int(stamp_s)
    stamp = store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp_s - sec) * 1e9)))
    return Header(seq=0, stamp=stamp, frame_id=frame_id) if ros1 else Header(stamp=stamp, frame_id=frame_id)


def messages(store, frame, depth_encoding, color_encoding, ros1=False):
    """(color, depth, info) sensor_msgs as the RealSense wrapper publishes them."""
    Image = store.types["sensor_msgs/msg/Image"]
    CameraInfo = store.types["sensor_msgs/msg/CameraInfo"]
    RegionOfInterest = store.types["sensor_msgs/msg/RegionOfInterest"]
    header = _header(store, frame.timestamp_s, "camera_color_optical_frame", ros1)
    k = frame.intrinsics
    h, w = k.height, k.width
    if depth_encoding == "16UC1":
        depth = np.round(frame.depth_m * 1000).astype("<u2")
    else:
        depth = frame.depth_m.astype("<f4")
    color = frame.color if color_encoding == "rgb8" else frame.color[:, :, ::-1]
    color_msg = Image(header=header, height=h, width=w, encoding=color_encoding, is_bigendian=0, step=3 * w,
                      data=np.ascontiguousarray(color).reshape(-1).view(np.uint8))
    depth_msg = Image(header=header, height=h, width=w, encoding=depth_encoding, is_bigendian=0,
                      step=depth.itemsize * w, data=depth.reshape(-1).view(np.uint8))
    fields = dict(header=header, height=h, width=w, distortion_model="plumb_bob", binning_x=0, binning_y=0,
                  roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    matrices = dict(d=np.zeros(5), k=k.matrix().reshape(-1), r=np.eye(3).reshape(-1),
                    p=np.hstack([k.matrix(), np.zeros((3, 1))]).reshape(-1))
    info = CameraInfo(**fields, **({name.upper(): value for name, value in matrices.items()} if ros1 else matrices))
    return {REALSENSE_CAMERA_TOPIC: color_msg, REALSENSE_DEPTH_TOPIC: depth_msg, REALSENSE_INFO_TOPIC: info}


def psm_messages(store, stamp_s, joints, jaw_rad, tool_pose, ros1=False):
    """The CRTK measured_js, jaw/measured_js and measured_cp of /PSM1/ at ``stamp_s``."""
    JointState = store.types["sensor_msgs/msg/JointState"]
    Pose, Point, Quaternion = (store.types[f"geometry_msgs/msg/{n}"] for n in ("Pose", "Point", "Quaternion"))
    header = _header(store, stamp_s, "PSM1_base", ros1)
    names = [f"joint_{i}" for i in range(len(joints))]
    empty = np.zeros(0)
    position, quaternion = pose_to_xyz_quat(tool_pose)
    return {
        "/PSM1/measured_js": JointState(header=header, name=names, position=np.asarray(joints, np.float64),
                                        velocity=empty, effort=empty),
        "/PSM1/jaw/measured_js": JointState(header=header, name=["jaw"], position=np.array([jaw_rad]),
                                            velocity=empty, effort=empty),
        "/PSM1/measured_cp": store.types["geometry_msgs/msg/PoseStamped"](
            header=header, pose=Pose(position=Point(x=position[0], y=position[1], z=position[2]),
                                     orientation=Quaternion(x=quaternion[0], y=quaternion[1], z=quaternion[2],
                                                            w=quaternion[3]))),
    }


def write_bag(path, frames, kind="ros2", depth_encoding="16UC1", color_encoding="rgb8", skip=(), psm=()):
    """A bag of ``frames`` on the RealSense topics (``skip``: topics left out), with the PSM states ``psm``
    ((stamp_s, joints, jaw_rad, tool_pose) each) on /PSM1/'s CRTK topics; returns the path to open."""
    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = {**IMAGE_TYPES, **(PSM_TYPES if psm else {})}
    if ros1:
        writer = Writer1(path)
    else:
        writer = Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3)
    timed = [(frame.timestamp_s, messages(store, frame, depth_encoding, color_encoding, ros1)) for frame in frames]
    timed += [(state[0], psm_messages(store, *state, ros1=ros1)) for state in psm]
    with writer:
        connections = {topic: writer.add_connection(topic, msgtype, typestore=store)
                       for topic, msgtype in types.items() if topic not in skip}
        for stamp_s, batch in sorted(timed, key=lambda item: item[0]):
            for topic, message in batch.items():
                if topic in connections:
                    data = (store.serialize_ros1 if ros1 else store.serialize_cdr)(message, types[topic])
                    writer.write(connections[topic], int(round(stamp_s * 1e9)), data)
    if kind == "mcap":
        return next(Path(path).glob("*.mcap"))
    return Path(path)


def frames_with_table(sim, n_frames, start_s=1000.0, period_s=0.1):
    """``n_frames`` simulated frames with the resection surface (a table) in view, as a real camera has it,
    each 1 mm nearer than the last (so that every frame differs), ``period_s`` apart from ``start_s``."""
    frame = sim.observe()
    k, pose = frame.intrinsics, frame.camera_to_scene
    v, u = np.mgrid[0:k.height, 0:k.width]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], -1) @ pose[:3, :3].T
    table = -pose[2, 3] / rays[..., 2]
    depth = np.where(frame.depth_m > 0, frame.depth_m, np.where(table > 0, table, 0.0))
    return [replace(frame, depth_m=(depth - 0.001 * i).astype(np.float32), timestamp_s=start_s + period_s * i)
            for i in range(n_frames)]


def write_folder(folder, frames):
    """``frames`` as a recording folder: 16-bit depth PNGs in mm and RGB PNGs, as the RealSense's 16UC1 and
    rgb8 images hold them, with ``camera.json``."""
    from PIL import Image

    folder = Path(folder)
    folder.mkdir()
    for i, frame in enumerate(frames):
        Image.fromarray(np.round(frame.depth_m * 1000).astype(np.uint16)).save(folder / f"depth_{i:04d}.png")
        Image.fromarray(frame.color).save(folder / f"color_{i:04d}.png")
    k = frames[0].intrinsics
    (folder / "camera.json").write_text(json.dumps({
        "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "camera_to_scene": frames[0].camera_to_scene.tolist()}))
    return folder
