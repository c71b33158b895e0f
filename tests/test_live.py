"""Live input in arrival order (what the ROS node sees) gives what offline replay gives."""

import numpy as np
from rosbags.highlevel import AnyReader

from shelfscan.compartment import load_compartments
from shelfscan.config import AssistedParams
from shelfscan.io.bag import typestore_for
from shelfscan.live import LiveAggregator
from shelfscan.replay import replay

NAME = "realistic_left_2-boxes"
PARAMS = AssistedParams(voxel_size_m=0.01)


def _events(bag):
    with AnyReader([bag], default_typestore=typestore_for(ros1=True)) as reader:
        for conn, t, raw in reader.messages():
            yield conn.topic, t, reader.deserialize(raw, conn.msgtype)


def _feed(live, events, *, skip_topics=()):
    for topic, t, msg in events:
        if topic in skip_topics:
            continue
        wall = t / 1e9  # the recorded clock stands in for the wall clock
        if topic == "/image_rect":
            live.on_image(msg, wall)
        elif topic == "/camera_info":
            live.on_camera_info(msg)
        else:
            live.on_tf(msg, static=topic == "/tf_static")
        live.poll(wall)
    live.poll(float("inf"))  # end of input: nothing waits any more


def test_live_order_equals_offline_replay(smoke_dir):
    compartments = load_compartments(smoke_dir / f"{NAME}.yaml")
    offline = replay(smoke_dir / f"{NAME}.bag", compartments, "assisted", PARAMS).aggregator.states["shelf_1_c2"]
    live = LiveAggregator(compartments, "assisted", PARAMS)
    _feed(live, _events(smoke_dir / f"{NAME}.bag"))
    state = live.aggregator.states["shelf_1_c2"]
    assert state.frames_integrated == offline.frames_integrated == 49
    np.testing.assert_array_equal(state.model.projection(), offline.model.projection())
    np.testing.assert_allclose(state.trajectory()[1], offline.trajectory()[1], atol=1e-12)
    assert live.resets == 0 and not live.problems


def test_bag_played_twice_resets_instead_of_corrupting(smoke_dir):
    compartments = load_compartments(smoke_dir / f"{NAME}.yaml")
    offline = replay(smoke_dir / f"{NAME}.bag", compartments, "assisted", PARAMS).aggregator.states["shelf_1_c2"]
    said = []
    live = LiveAggregator(
        compartments,
        "assisted",
        PARAMS,
        on_problem=lambda r, m: said.append((r, m)),
        on_reset=lambda why: said.append(("reset", why)),
    )
    events = list(_events(smoke_dir / f"{NAME}.bag"))
    _feed(live, events)
    _feed(live, events)
    assert live.resets == 1 and "time jumped back" in live.last_reset
    assert said == [("reset", live.last_reset)]
    state = live.aggregator.states["shelf_1_c2"]
    assert state.frames_integrated == 49  # only the second play, cleanly
    np.testing.assert_array_equal(state.model.projection(), offline.model.projection())


def test_missing_camera_info_is_counted_and_reported_once(smoke_dir):
    compartments = load_compartments(smoke_dir / f"{NAME}.yaml")
    said = []
    live = LiveAggregator(compartments, "assisted", PARAMS, on_problem=lambda r, m: said.append(r))
    _feed(live, _events(smoke_dir / f"{NAME}.bag"), skip_topics={"/camera_info"})
    state = live.aggregator.states["shelf_1_c2"]
    assert state.frames_integrated == 0
    assert state.skipped["no_camera_info"] == 49 == live.problems["no_camera_info"]
    assert said == ["no_camera_info"]


def test_images_delivered_ahead_of_tf_are_no_time_jump(smoke_dir):
    """A client library may hand over a backlog of images seconds before the tf of the same time
    (ROS 2's executor after a pause): each stream is monotonic, so nothing is reset, and the images
    wait for their tf."""
    compartments = load_compartments(smoke_dir / f"{NAME}.yaml")
    offline = replay(smoke_dir / f"{NAME}.bag", compartments, "assisted", PARAMS).aggregator.states["shelf_1_c2"]
    live = LiveAggregator(compartments, "assisted", PARAMS)
    events = list(_events(smoke_dir / f"{NAME}.bag"))
    # every image and camera_info 1.5 s early (within max_wait_wall_s): each stream keeps its order
    early = [(topic, t - (1_500_000_000 if topic != "/tf" else 0), msg) for topic, t, msg in events]
    early.sort(key=lambda e: e[1])
    _feed(live, early)
    assert live.resets == 0
    state = live.aggregator.states["shelf_1_c2"]
    assert state.frames_integrated == 49, state.skipped
    np.testing.assert_array_equal(state.model.projection(), offline.model.projection())


def test_warm_up_runs_every_approach_on_a_throwaway_model():
    from shelfscan.config import FusedParams, KinfuParams
    from shelfscan.live import warm_up

    for name, params in (("assisted", PARAMS), ("kinfu", KinfuParams(voxel_size_m=0.004)), ("fused", FusedParams())):
        warm_up(name, params)  # raises if a kernel fails on the synthetic frames
