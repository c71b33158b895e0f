"""`reconstruct --rerun FILE.rrd`: a Rerun recording of a run (the optional `viz` extra), for
`rerun FILE.rrd`. Per compartment, in its frame (C, z up), entity paths under `/<frame_id>/`:

- `box`: the compartment's volume (static); timelines `frame` (images read) and `stamp`;
- `camera`: per integrated image the estimated sensor pose T_C_S as it stood when the image came,
  a pinhole with the image's intrinsics (RDF optical frame), and `camera/depth` the depth image
  (m, 0 = no return);
- `camera_true`: the true pose where a simulated recording's truth is given;
- `trajectory` (and `trajectory_true`): the positions so far; at the end the final trajectory
  (trajectory.tum's: Fused re-anchors its model as it goes, which moves earlier poses);
- at the end, `mesh` (the model's surface, mesh.ply's) and `projection` (the map as the robot sees it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shelfscan.aggregator import SceneAggregator
from shelfscan.errors import ConfigError
from shelfscan.evaluation.evaluate import Truth
from shelfscan.files import writable_file
from shelfscan.frames import DepthFrame
from shelfscan.io.outputs import colour_image

APPLICATION_ID = "shelfscan"


def _rerun():
    try:
        import rerun
    except ImportError:
        raise ConfigError("--rerun: needs the optional 'viz' extra (pip install 'shelfscan[viz]')") from None
    return rerun


class RerunLog:
    """replay's observe callback (see replay.replay) writing a .rrd file as the frames come."""

    def __init__(self, path: Path | str, truth: Truth | None = None) -> None:
        rr = self.rr = _rerun()
        self.path = Path(path)
        writable_file(self.path, "--rerun")  # before any work
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.truth = truth
        self.stream = rr.RecordingStream(APPLICATION_ID)
        try:
            self.stream.save(str(self.path))
        except RuntimeError as err:
            raise ConfigError(f"--rerun {self.path}: cannot write there ({err})") from None
        self._logged: dict[str, int] = {}  # frames logged per compartment
        self._true: dict[str, list[np.ndarray]] = {}
        self._frame = 0

    def _true_pose(self, frame_id: str, stamp_ns: int) -> np.ndarray | None:
        if self.truth is None or self.truth.frame_id != frame_id:
            return None
        n = int(np.searchsorted(self.truth.gt_stamps_ns, stamp_ns))
        if n < len(self.truth.gt_stamps_ns) and self.truth.gt_stamps_ns[n] == stamp_ns:
            return self.truth.gt_poses[n]
        return None

    def _start(self, frame_id: str, state) -> None:
        rr = self.rr
        self.stream.log(f"/{frame_id}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if state.compartment is not None:
            self.stream.log(
                f"/{frame_id}/box",
                rr.Boxes3D(half_sizes=[state.compartment.half_extents_m], centers=[[0.0, 0.0, 0.0]]),
                static=True,
            )

    def __call__(self, done: int, expected: int, frame: DepthFrame | None, aggregator: SceneAggregator) -> None:
        if frame is None:
            return
        rr = self.rr
        self._frame = done
        self.stream.set_time("frame", sequence=done)
        self.stream.set_time("stamp", timestamp=frame.stamp_ns * 1e-9)
        for frame_id, state in aggregator.states.items():
            if len(state.stamps_ns) <= self._logged.get(frame_id, 0) or state.stamps_ns[-1] != frame.stamp_ns:
                continue  # this compartment did not take the frame
            if frame_id not in self._logged:
                self._start(frame_id, state)
            self._logged[frame_id] = len(state.stamps_ns)
            _, poses = state.trajectory()
            T_C_S = poses[-1]
            self.stream.log(f"/{frame_id}/camera", rr.Transform3D(translation=T_C_S[:3, 3], mat3x3=T_C_S[:3, :3]))
            camera = frame.camera
            self.stream.log(
                f"/{frame_id}/camera",
                rr.Pinhole(
                    focal_length=[camera.fx, camera.fy],
                    principal_point=[camera.cx, camera.cy],
                    resolution=[camera.width, camera.height],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.1,
                ),
            )
            depth = np.nan_to_num(frame.depth_m, nan=0.0)
            self.stream.log(f"/{frame_id}/camera/depth", rr.DepthImage(depth, meter=1.0))
            self.stream.log(f"/{frame_id}/trajectory", rr.LineStrips3D([poses[:, :3, 3]]))
            T_true = self._true_pose(frame_id, frame.stamp_ns)
            if T_true is not None:
                self._true.setdefault(frame_id, []).append(T_true[:3, 3])
                self.stream.log(
                    f"/{frame_id}/camera_true", rr.Transform3D(translation=T_true[:3, 3], mat3x3=T_true[:3, :3])
                )
                self.stream.log(
                    f"/{frame_id}/trajectory_true",
                    rr.LineStrips3D([np.array(self._true[frame_id])], colors=[0, 200, 0]),
                )

    def finish(self, aggregator: SceneAggregator, projections: dict[str, np.ndarray | None]) -> None:
        """The models' surfaces and the projections, at the last frame's time; closes the file."""
        rr = self.rr
        self.stream.set_time("frame", sequence=self._frame)
        for frame_id, state in aggregator.states.items():
            if state.stamps_ns:
                self.stream.log(f"/{frame_id}/trajectory", rr.LineStrips3D([state.trajectory()[1][:, :3, 3]]))
            vertices, triangles, normals = state.model.mesh()
            if len(triangles):
                self.stream.log(
                    f"/{frame_id}/mesh",
                    rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_normals=normals),
                )
            D = projections.get(frame_id)
            if D is not None and state.compartment is not None:
                self.stream.log(f"/{frame_id}/projection", rr.Image(colour_image(D, state.compartment.depth_m)))
        self.stream.flush()
        self.stream.disconnect()
