"""Live input in arrival order (what the ROS node sees) gives what offline replay gives."""

import numpy as np
from rosbags.highlevel import AnyReader

from shelfscan.compartment import load_compartments
from shelfscan.config import AssistedParams
from shelfscan.io.bag import typestore_for
from shelfscan.live import LiveAggregator, LiveParams
from shelfscan.replay import replay

NAME = "realistic_left_2-boxes"
PARAMS = AssistedParams(voxel_size_m=0.01)
# the recorded clock stands in for the wall clock, and an image waits for its tf; these tests are
# about arrival order and time jumps, so every image is integrated however late (no latency bound)
EVERY = LiveParams(max_latency_s=0)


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
    live = LiveAggregator(compartments, "assisted", PARAMS, EVERY)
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
        EVERY,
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
    live = LiveAggregator(compartments, "assisted", PARAMS, EVERY, on_problem=lambda r, m: said.append(r))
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
    live = LiveAggregator(compartments, "assisted", PARAMS, EVERY)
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


class _SlowNode:
    """A node whose every integration costs `cost_s` of its own (fake) clock."""

    def __init__(self, live, cost_s):
        self.now = 0.0
        process = live.aggregator.process

        def slow(frame):
            self.now += cost_s
            return process(frame)

        live.aggregator.process = slow


def _run_slow(live, events, node, latencies):
    """Deliver each message once the node's clock passes its recorded time; integrate one ready
    image at a time, as NodeCore does; an idle node waits for the next message."""
    times = [t / 1e9 for _, t, _ in events]
    node.now, n = times[0], 0
    while n < len(events) or live.pending:
        while n < len(events) and times[n] <= node.now:
            topic, _, msg = events[n]
            if topic == "/image_rect":
                live.on_image(msg, times[n])
            elif topic == "/camera_info":
                live.on_camera_info(msg)
            else:
                live.on_tf(msg, static=topic == "/tf_static")
            n += 1
        if live.poll(node.now, max_images=1):
            latencies += [node.now - received for received in live.integrated_received]
        else:
            node.now = times[n] if n < len(events) else node.now + 0.5


def test_a_node_slower_than_its_camera_thins_the_stream_evenly_and_keeps_the_newest(smoke_dir, monkeypatch):
    """10 Hz images, 0.15 s an integration, a 0.25 s bound: about two images in three integrated,
    the skipped ones spread over the stream (never two in a row), every integrated image within
    the bound but the last (the newest waiting is integrated however late), every image integrated or
    counted, and the scan's last image in the map."""
    import time as time_module

    compartments = load_compartments(smoke_dir / f"{NAME}.yaml")
    bound, cost = 0.25, 0.15
    live = LiveAggregator(compartments, "assisted", PARAMS, LiveParams(max_latency_s=bound))
    node = _SlowNode(live, cost)
    monkeypatch.setattr(time_module, "perf_counter", lambda: node.now)  # the cost the live layer measures
    events = list(_events(smoke_dir / f"{NAME}.bag"))
    latencies = []
    _run_slow(live, events, node, latencies)
    state = live.aggregator.states["shelf_1_c2"]
    images = [msg.header.stamp for topic, _, msg in events if topic == "/image_rect"]
    assert state.frames_integrated + state.skipped["behind"] == len(images) == 49, state.skipped
    assert state.skipped["behind"] == live.behind > 0 and set(state.skipped) == {"behind"}
    assert 0.5 <= state.frames_integrated / len(images) <= 0.8
    # within the bound (to the stamps' jitter), but the scan's last image: the newest is never skipped
    assert max(latencies[:-1]) <= bound + 0.003 and latencies[-1] <= bound + cost
    last = images[-1]
    assert state.stamps_ns[-1] == last.sec * 1_000_000_000 + last.nanosec  # the newest is never skipped
    integrated = set(state.stamps_ns)
    kept = [s.sec * 1_000_000_000 + s.nanosec in integrated for s in images]
    assert not any(a == b is False for a, b in zip(kept, kept[1:]))  # never two skipped in a row
    assert live.handled == len(images)


def test_without_a_bound_a_slow_node_integrates_every_image(smoke_dir, monkeypatch):
    import time as time_module

    compartments = load_compartments(smoke_dir / f"{NAME}.yaml")
    live = LiveAggregator(compartments, "assisted", PARAMS, EVERY)
    node = _SlowNode(live, 0.15)
    monkeypatch.setattr(time_module, "perf_counter", lambda: node.now)
    latencies = []
    _run_slow(live, list(_events(smoke_dir / f"{NAME}.bag")), node, latencies)
    assert live.aggregator.states["shelf_1_c2"].frames_integrated == 49 and live.behind == 0
    assert max(latencies) > 1.0  # it fell seconds behind


def test_fused_images_waiting_for_tf_are_prepared_meanwhile_and_give_the_offline_result(smoke_dir):
    """Fused reads tf for every image: an image that arrives before its tf is decoded and its
    pyramid made while it waits (LiveAggregator._prepare_head), and the map and poses are still
    those of offline replay."""
    from shelfscan.config import FusedParams

    params = FusedParams(voxel_size_m=0.01)
    compartments = load_compartments(smoke_dir / f"{NAME}.yaml")
    offline = replay(smoke_dir / f"{NAME}.bag", compartments, "fused", params).aggregator.states["shelf_1_c2"]
    live = LiveAggregator(compartments, "fused", params, EVERY)
    prepared = []
    prepare = live.aggregator.prepare
    live.aggregator.prepare = lambda frame: (prepared.append(frame.stamp_ns), prepare(frame))
    events = list(_events(smoke_dir / f"{NAME}.bag"))
    early = [(topic, t - (100_000_000 if topic != "/tf" else 0), msg) for topic, t, msg in events]
    _feed(live, sorted(early, key=lambda e: e[1]))
    state = live.aggregator.states["shelf_1_c2"]
    assert state.frames_integrated == offline.frames_integrated == 49
    assert len(prepared) == len(set(prepared)) >= 40  # once each, while they waited
    np.testing.assert_array_equal(state.model.projection(), offline.model.projection())
    np.testing.assert_array_equal(state.trajectory()[1], offline.trajectory()[1])
