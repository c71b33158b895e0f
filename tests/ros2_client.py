"""A ROS 2 client of the scene_aggregator for the tests, run by the ROS 2 venv's Python in its own
process (the test suite's venv has ROS 1, whose module names the ROS 2 wheels share).

    python ros2_client.py wait-service NAME TIMEOUT_S
    python ros2_client.py call FRAME OUT.npz             the projection and the reply's fields
    python ros2_client.py hammer FRAME THREADS CALLS OUT.npz   calls from THREADS threads once an image is in
    python ros2_client.py detect FRAME                   the boxes of ~/detect_boxes
    python ros2_client.py reset FRAME
    python ros2_client.py manage add|remove FRAME [W D H [NAME:W,D,H ...]]  (articles after the size)
    python ros2_client.py diagnostics TIMEOUT_S KEY...   the first /diagnostics holding every KEY
    python ros2_client.py latched TOPIC image|cloud TIMEOUT_S   one message of a transient-local topic

Replies are one JSON line on stdout.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from shelfscan_msgs.srv import DetectBoxes, ManageCompartments, ReqAggSceneData, ResetCompartment

NODE = "/scene_aggregator"


def _call(node, srv_type, name, request, timeout_s=30.0):
    client = node.create_client(srv_type, name)
    if not client.wait_for_service(timeout_sec=timeout_s):
        raise SystemExit(f"service {name} not available")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    future = client.call_async(request)
    executor.spin_until_future_complete(future, timeout_sec=timeout_s)
    executor.remove_node(node)
    if not future.done():
        raise SystemExit(f"service {name}: no reply in {timeout_s} s")
    return future.result()


def _projection(reply) -> np.ndarray:
    p = reply.projection
    assert p.encoding == "32FC1" and not p.is_bigendian
    return np.frombuffer(bytes(p.data), np.float32).reshape(p.height, p.width)


def _fields(reply) -> dict:
    return {
        "success": reply.success,
        "message": reply.message,
        "images_integrated": reply.images_integrated,
        "resets": reply.resets,
        "voxel_size_m": reply.voxel_size_m,
        "size": [reply.compartment_size_m.x, reply.compartment_size_m.y, reply.compartment_size_m.z],
        "last_image_stamp_ns": reply.last_image_stamp.sec * 1_000_000_000 + reply.last_image_stamp.nanosec,
        "images_skipped": reply.images_skipped,
        "images_skipped_behind": reply.images_skipped_behind,
        "frame_id": reply.projection.header.frame_id,
    }


def main(argv: list[str]) -> dict:
    command, *args = argv
    rclpy.init()
    node = rclpy.create_node("shelfscan_test_client")
    if command == "wait-service":
        client = node.create_client(ReqAggSceneData, args[0])
        return {"available": client.wait_for_service(timeout_sec=float(args[1]))}
    if command == "call":
        reply = _call(
            node, ReqAggSceneData, "/req_agg_scene_data", ReqAggSceneData.Request(compartment_frame_id=args[0])
        )
        np.savez(args[1], projection=_projection(reply) if reply.success else np.zeros((0, 0), np.float32))
        return _fields(reply)
    if command == "call-after-last":
        # watch the image topic; 50 ms after the scan's last image (its count given), ask for the map
        frame, topic, images, after_s = args[0], args[1], int(args[2]), float(args[3])
        from sensor_msgs.msg import Image

        seen = []
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(Image, topic, lambda msg: seen.append(msg.header.stamp), qos)
        client = node.create_client(ReqAggSceneData, "/req_agg_scene_data")  # discovered before the call
        if not client.wait_for_service(timeout_sec=30.0):
            raise SystemExit("service /req_agg_scene_data not available")
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        print("subscribed", flush=True)
        deadline = time.monotonic() + 120.0
        while len(seen) < images and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        time.sleep(after_s)
        start = time.monotonic()
        future = client.call_async(ReqAggSceneData.Request(compartment_frame_id=frame))
        executor.spin_until_future_complete(future, timeout_sec=30.0)
        took = time.monotonic() - start
        if not future.done():
            raise SystemExit("service /req_agg_scene_data: no reply in 30 s")
        reply = future.result()
        last = seen[-1] if seen else None
        return {
            **_fields(reply),
            "call_s": took,
            "images_seen": len(seen),
            "last_seen_stamp_ns": last.sec * 1_000_000_000 + last.nanosec if last else None,
        }
    if command == "hammer":
        frame, threads, calls, out = args[0], int(args[1]), int(args[2]), args[3]
        replies, errors = [], []

        def client():
            own = rclpy.create_node(f"shelfscan_test_client_{threading.get_ident()}")
            for _ in range(calls):
                try:
                    reply = _call(
                        own, ReqAggSceneData, "/req_agg_scene_data", ReqAggSceneData.Request(compartment_frame_id=frame)
                    )
                    replies.append((reply.success, reply.images_integrated, _projection(reply)))
                except (Exception, SystemExit) as err:  # noqa: BLE001 - a failed call is what the test counts
                    errors.append(repr(err))
                time.sleep(0.02)
            own.destroy_node()

        # the calls start with the playback's first integrated image, so that they overlap it even
        # where the player takes seconds to start (a loaded machine)
        request = ReqAggSceneData.Request(compartment_frame_id=frame)
        deadline = time.monotonic() + 60.0
        while _call(node, ReqAggSceneData, "/req_agg_scene_data", request).images_integrated == 0:
            if time.monotonic() > deadline:
                break
            time.sleep(0.05)
        workers = [threading.Thread(target=client) for _ in range(threads)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        np.savez(
            out,
            success=np.array([r[0] for r in replies]),
            counts=np.array([r[1] for r in replies]),
            projections=np.stack([r[2] for r in replies]) if replies else np.zeros((0, 0, 0), np.float32),
        )
        return {"replies": len(replies), "errors": errors}
    if command == "detect":
        request = DetectBoxes.Request(compartment_frame_id=args[0])
        reply = _call(node, DetectBoxes, f"{NODE}/detect_boxes", request)
        boxes = [
            {
                "x_min_m": b.x_min_m,
                "x_max_m": b.x_max_m,
                "z_min_m": b.z_min_m,
                "z_max_m": b.z_max_m,
                "distance_m": b.distance_m,
                "confidence": b.confidence,
                "article": b.article,
                "split": b.split,
                "pick_point": [b.pick_point.x, b.pick_point.y, b.pick_point.z],
            }
            for b in reply.boxes
        ]
        return {
            "success": reply.success,
            "message": reply.message,
            "images_integrated": reply.images_integrated,
            "boxes": boxes,
        }
    if command == "reset":
        reply = _call(
            node, ResetCompartment, f"{NODE}/reset_compartment", ResetCompartment.Request(compartment_frame_id=args[0])
        )
        return {"success": reply.success, "message": reply.message}
    if command == "manage":
        action = {"add": ManageCompartments.Request.ADD, "remove": ManageCompartments.Request.REMOVE}[args[0]]
        from shelfscan_msgs.msg import Article

        sizes = [v for v in args[2:] if ":" not in v]
        articles = []
        for text in (v for v in args[2:] if ":" in v):
            name, dims = text.split(":")
            w, d, h = (float(x) for x in dims.split(","))
            articles.append(Article(name=name, width_m=w, depth_m=d, height_m=h))
        request = ManageCompartments.Request(
            action=action, frame_id=args[1], size=[float(v) for v in sizes], articles=articles
        )
        reply = _call(node, ManageCompartments, f"{NODE}/manage_compartments", request)
        return {"success": reply.success, "message": reply.message, "active": list(reply.active_compartments)}
    if command == "diagnostics":
        from diagnostic_msgs.msg import DiagnosticArray

        timeout_s, keys = float(args[0]), args[1:]
        found = {}

        def on_message(msg):
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                if all(k in values for k in keys) and not found:
                    found.update(values, stamp_ns=msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

        node.create_subscription(DiagnosticArray, "/diagnostics", on_message, 10)
        deadline = time.monotonic() + timeout_s
        while not found and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        return found
    if command == "latched":
        from sensor_msgs.msg import Image, PointCloud2

        topic, kind, timeout_s = args[0], args[1], float(args[2])
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        got = []
        node.create_subscription({"image": Image, "cloud": PointCloud2}[kind], topic, got.append, qos)
        deadline = time.monotonic() + timeout_s
        while not got and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        if not got:
            return {}
        msg = got[0]
        out = {"frame_id": msg.header.frame_id, "height": msg.height, "width": msg.width}
        if kind == "cloud":
            out["fields"] = [f.name for f in msg.fields]
            points = np.frombuffer(bytes(msg.data), np.float32).reshape(msg.width, len(msg.fields))
            out["finite"] = bool(np.isfinite(points).all())
            out["normals_unit"] = bool(
                len(msg.fields) < 6 or np.allclose(np.linalg.norm(points[:, 3:6], axis=1), 1.0, atol=1e-3)
            )
        return out
    raise SystemExit(f"unknown command {command}")


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:])))
