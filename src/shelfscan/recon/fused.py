"""The Fused approach: depth alignment that keeps the odometry where the shelf cannot constrain the pose.

Each frame starts from the previous estimate moved by the tf increment between the two image
stamps. Frame-to-model point-to-plane ICP (KinectFusion's parts) is solved as a MAP problem with
that increment as a prior, in camera-centred coordinates u = (rotation, camera-centre displacement)
so rotations and translations are comparable. Every iteration the depth's information matrix is
eigen-decomposed; along eigen-directions where it is weaker than the prior's (the motion along an
empty shelf), the step takes the prior's value instead (solution remapping, Zhang, Kaess & Singh,
ICRA 2016). Residuals are Huber-weighted against flying pixels and missing returns. The model's
world frame is re-anchored in the compartment from every frame's tf pose (their mean offset, but
the first frame's along an axis where tf drifts), so the first frame's localisation error is
averaged out rather than inherited; then the compartment's own faces (pillars, back panel, floor,
ceiling) seen in the model fix its position absolutely, where tf's average over a scan cannot.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from shelfscan import geometry
from shelfscan.config import Compartment, FusedParams
from shelfscan.errors import FrameSkipped
from shelfscan.recon.kinfu import KinfuModel, KinfuTracker

AXES = ("rx", "ry", "rz", "x", "y", "z")  # u coordinates, in the compartment frame
FACING_COS = 0.85  # a surface faces along an axis when its normal is within ~32 deg of it


def _skew(c: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])


class FusedTracker(KinfuTracker):
    def __init__(self, volume, params: FusedParams) -> None:
        super().__init__(volume, params)
        self._hint_prev: np.ndarray | None = None
        self._stamp_prev: int | None = None
        self._reset_anchor()

    def _reset_anchor(self) -> None:
        # running sums over frames of: quaternion outer products, tf and tracked positions, and
        # those times t (s since the first frame); the first stamp
        self._anchor_quat_outer = np.zeros((4, 4))
        self._anchor_sums = {key: np.zeros(3) for key in ("hint", "tracked", "t_hint", "t_tracked")}
        self._anchor_t = np.zeros(2)  # sum of t, of t^2
        self._anchor_count = 0
        self._anchor_first_ns: int | None = None
        self._anchor_last_s = 0.0
        # per translation axis: the summed share of it that lay in the depth's degenerate directions
        self._degenerate_sum = np.zeros(3)
        self._tracked_lo, self._tracked_hi = np.full(3, np.inf), np.full(3, -np.inf)
        self._tracked_with_prior = 0

    def reset(self) -> None:
        super().reset()
        self._hint_prev = self._stamp_prev = None
        self._reset_anchor()

    @property
    def anchor_frames(self) -> int:
        """Frames whose (tf, tracked) pose pair the anchor holds."""
        return self._anchor_count

    @property
    def travel_axis(self) -> int | None:
        """The world axis along which the tracked sensor travelled farthest (None before a frame)."""
        extent = self._tracked_hi - self._tracked_lo
        return int(np.argmax(extent)) if np.isfinite(extent).all() else None

    @property
    def degenerate_share(self) -> np.ndarray:
        """Per translation axis (x, y, z): the mean over the frames tracked with a prior of how much
        of that axis lay in directions the depth could not constrain (1 = always taken from tf)."""
        return self._degenerate_sum / max(self._tracked_with_prior, 1)

    def T_C_W(self) -> np.ndarray:
        """The tracker's world frame W in the compartment frame C, from every integrated frame's tf.

        W is where the first frame's tf pose put it, so it carries that one localisation error. The
        localisation's later corrections are independent of it, and the tracked poses keep the
        relative motion right, so the anchor is the one that fits all frames: the mean of
        R_tf R_W^T (the chordal mean: the principal eigenvector of the summed quaternion outer
        products), then, per axis, the mean of the residuals r = t_tf - R t_W. Unless tf drifts:
        where r trends by more than `reanchor_max_trend_m` over the scan (a localisation that fixes
        itself every second or so does not; one that has lost itself does, Fig. 4.7), that axis
        keeps the trend line's value at the first frame, as KinectFusion keeps its first pose.
        Kept as running sums: a node running for hours holds a few dozen numbers. Identity with
        re-anchoring off or before the second frame."""
        n = self._anchor_count
        if not self.params.reanchor or n < 2:
            return np.eye(4)
        _, vectors = np.linalg.eigh(self._anchor_quat_outer)
        R = Rotation.from_quat(vectors[:, -1]).as_matrix()
        sums = self._anchor_sums
        sum_r = sums["hint"] - R @ sums["tracked"]
        sum_tr = sums["t_hint"] - R @ sums["t_tracked"]
        sum_t, sum_tt = self._anchor_t
        spread = n * sum_tt - sum_t ** 2
        slope = (n * sum_tr - sum_t * sum_r) / spread if spread > 0 else np.zeros(3)
        mean_r, mean_t = sum_r / n, sum_t / n
        drifting = np.abs(slope * self._anchor_last_s) > self.params.reanchor_max_trend_m
        t = np.where(drifting, mean_r - slope * mean_t, mean_r)
        return geometry.transform(R, t)

    def _add_anchor_pair(self, stamp_ns: int, T_hint: np.ndarray, T_tracked: np.ndarray) -> None:
        if self._anchor_first_ns is None:
            self._anchor_first_ns = stamp_ns
        t = (stamp_ns - self._anchor_first_ns) * 1e-9
        q = Rotation.from_matrix(T_hint[:3, :3] @ T_tracked[:3, :3].T).as_quat()
        self._anchor_quat_outer += np.outer(q, q)  # sign-free: q and -q give the same outer product
        sums = self._anchor_sums
        sums["hint"] += T_hint[:3, 3]
        sums["tracked"] += T_tracked[:3, 3]
        self._tracked_lo = np.minimum(self._tracked_lo, T_tracked[:3, 3])
        self._tracked_hi = np.maximum(self._tracked_hi, T_tracked[:3, 3])
        sums["t_hint"] += t * T_hint[:3, 3]
        sums["t_tracked"] += t * T_tracked[:3, 3]
        self._anchor_t += (t, t * t)
        self._anchor_count += 1
        self._anchor_last_s = t

    def prior_information(self, distance_m: float, dt_s: float) -> np.ndarray:
        p = self.params
        sigma_t = max(p.odom_sigma_floor_m, p.odom_sigma_per_m * distance_m + p.odom_sigma_m_per_s * dt_s)
        sigma_r = math.radians(max(p.odom_sigma_floor_deg, p.odom_sigma_deg_per_m * distance_m
                                   + p.odom_sigma_deg_per_s * dt_s))
        return np.diag([sigma_r ** -2] * 3 + [sigma_t ** -2] * 3)

    def _with_plane_motion(self, T_prior: np.ndarray, info_prior: np.ndarray, dt_s: float):
        """The tf prior fused with this robot's motion model: the sensor moves in the shelf's vertical
        plane, so since the previous frame it has neither turned nor moved across the shelf (world
        y), but for the tower sway (`plane_sigma_deg_per_s`, `plane_sigma_m_per_s`). Both priors are
        Gaussian in the u coordinates around T_prior; returns their product's mean and information."""
        p = self.params
        sigma_r = math.radians(max(p.odom_sigma_floor_deg, p.plane_sigma_deg_per_s * dt_s))
        sigma_y = max(p.odom_sigma_floor_m, p.plane_sigma_m_per_s * dt_s)
        info_plane = np.diag([sigma_r ** -2] * 3 + [0.0, sigma_y ** -2, 0.0])
        T_prev = self.T_W_C
        plane_offset = np.concatenate([Rotation.from_matrix(T_prev[:3, :3] @ T_prior[:3, :3].T).as_rotvec(),
                                       [0.0, T_prev[1, 3] - T_prior[1, 3], 0.0]])
        info = info_prior + info_plane
        mean = np.linalg.solve(info, info_plane @ plane_offset)  # the tf prior's offset is 0
        T = geometry.transform(Rotation.from_rotvec(mean[:3]).as_matrix() @ T_prior[:3, :3], T_prior[:3, 3] + mean[3:])
        return T, info

    def facing_shares(self) -> np.ndarray:
        """Per world axis: the share of the model's surface in view (the last raycast) whose normal
        lies within acos(FACING_COS) of that axis; 0 where nothing is in view."""
        normals = self._model[0][2]
        valid = ~np.isnan(normals[..., 0])
        seen = int(np.count_nonzero(valid))
        if not seen:
            return np.zeros(3)
        return np.count_nonzero(np.abs(normals[valid]) > FACING_COS, axis=0) / seen

    def _track_fused(self, levels, T_prior: np.ndarray, info_prior: np.ndarray):
        p = self.params
        last = {"eig": np.zeros(6), "constrained": np.ones(6, bool), "remapped": np.zeros((6, 6))}
        # Translation axes no surface in view faces: the Hessian cannot tell them (noisy normals of the
        # surfaces parallel to them give it spurious information, and ICP slid ~1 mm a frame along an
        # empty shelf), so the step along them is the prior's whatever the eigenvalues say.
        facing = self.facing_shares()
        unseen_axes = [np.eye(6)[:, 3 + a] for a in range(3) if facing[a] < p.facing_min_fraction]

        def solve(A, b, inliers, level, T):
            # xi = (omega, tau) -> u = (omega, d), d = tau + omega x c: the camera centre's motion
            c = T[:3, 3]
            M_inv = np.eye(6)
            M_inv[3:, :3] = _skew(c)
            scale = p.icp_effective_points / (max(inliers, 1) * p.icp_sigma_m ** 2)
            A_u = M_inv.T @ A @ M_inv * scale
            b_u = M_inv.T @ b * scale
            # where the estimate stands relative to the prior, in u
            offset = np.concatenate([Rotation.from_matrix(T[:3, :3] @ T_prior[:3, :3].T).as_rotvec(),
                                     c - T_prior[:3, 3]])
            to_prior = -offset
            H, g = A_u, b_u
            if p.use_prior:
                H, g = A_u + info_prior, b_u + info_prior @ to_prior
            eig, vectors = np.linalg.eigh(A_u)
            prior_along = np.einsum("ij,ik,kj->j", vectors, info_prior, vectors)
            constrained = eig >= p.degeneracy_factor * prior_along
            # the projection onto the directions that take the prior's value
            weak = np.column_stack([vectors[:, ~constrained], *unseen_axes])
            remapped = np.zeros((6, 6))
            if weak.shape[1]:
                basis, singular, _ = np.linalg.svd(weak, full_matrices=False)
                basis = basis[:, singular > 1e-9]
                remapped = basis @ basis.T
            last.update(eig=eig, constrained=constrained, remapped=remapped)
            if not p.use_prior and inliers < 6:
                return None
            step = np.linalg.lstsq(H, g, rcond=None)[0]
            if p.degeneracy_handling:
                step = step - remapped @ step + remapped @ to_prior
            return M_inv @ step

        T, stats = self._icp(levels, T_prior.copy(), solve, p.huber_delta_m)
        eig, constrained = last["eig"], last["constrained"]
        # how much of each translation axis the remapping took from the prior
        degenerate_xyz = np.diag(last["remapped"])[3:] if p.degeneracy_handling else np.zeros(3)
        # with a prior, a blinded sensor is no failure: the odometry carries the frame
        turned = self._check(levels, stats, T_prior, T, need_inliers=not p.use_prior, what="depth moved the prior")
        stats.update({
            "eigenvalues": [float(e) for e in eig],
            "constrained": [int(x) for x in constrained],
            "facing_xyz": [round(float(x), 4) for x in facing],
            "prior_correction_mm": 1e3 * float(np.linalg.norm(T[:3, 3] - T_prior[:3, 3])),
            "prior_correction_deg": turned,
            "degenerate_xyz": [round(float(x), 4) for x in degenerate_xyz],
        })
        self._degenerate_sum += degenerate_xyz
        self._tracked_with_prior += 1
        return T, stats

    def process_fused(self, depth, camera, T_W_C_hint: np.ndarray, stamp_ns: int, derived: dict | None = None):
        if T_W_C_hint is None:
            raise FrameSkipped("the Fused approach needs the tf pose of every image", reason="no_pose_hint")
        if not self.initialised:
            T, diag = self.process(depth, camera, T_W_C_hint, derived=derived)
        else:
            increment = geometry.inverse(self._hint_prev) @ T_W_C_hint  # what tf says the sensor did
            T_prior = self.T_W_C @ increment
            distance = float(np.linalg.norm(increment[:3, 3]))
            dt_s = (stamp_ns - self._stamp_prev) / 1e9
            info = self.prior_information(distance, dt_s)
            if self.params.plane_motion_prior:
                T_prior, info = self._with_plane_motion(T_prior, info, dt_s)
            T, diag = self.process(depth, camera, None, derived=derived,
                                   tracker=lambda levels: self._track_fused(levels, T_prior, info))
        self._hint_prev, self._stamp_prev = T_W_C_hint, stamp_ns
        self._add_anchor_pair(stamp_ns, np.asarray(T_W_C_hint, float), T)
        return T, diag


def compartment_faces(compartment: Compartment) -> list[tuple[int, float, int]]:
    """The faces bounding a compartment, as (axis, coordinate, sign of the normal facing into it)."""
    w, d, h = compartment.half_extents_m
    return [(0, -w, +1), (0, w, -1), (1, -d, +1), (2, -h, +1), (2, h, -1)]  # the front (+y) is open


def structure_offset(points_C: np.ndarray, normals_C: np.ndarray, compartment: Compartment, window_m: float,
                     min_points: int, min_cos: float = 0.9, travel_axis: int | None = None
                     ) -> tuple[np.ndarray, list[int]]:
    """Translation that puts the model's compartment faces onto the compartment's, per axis: the
    votes (face coordinate - point coordinate) of the surface points within window_m of a face of
    that axis whose normal is within acos(min_cos) of the face's. Along the travel axis the faces at
    either end are seen by different stretches of the scan, and the offset that fits the whole scan
    lies between theirs: there each face with at least min_points votes gives its median and the
    axis their mean. Across it every frame sees both faces (the floor far better than the ceiling
    just above the camera): the median of all the axis's votes, if at least min_points. An axis
    without enough votes gets 0. Returns (offset, votes per axis)."""
    offset, counts = np.zeros(3), []
    for axis in range(3):
        per_face = []
        for a, coord, sign in compartment_faces(compartment):
            if a == axis:
                sel = (np.abs(points_C[:, axis] - coord) < window_m) & (normals_C[:, axis] * sign > min_cos)
                per_face.append(coord - points_C[sel, axis])
        votes = np.concatenate(per_face) if per_face else np.zeros(0)
        counts.append(int(len(votes)))
        if axis == travel_axis:
            medians = [float(np.median(v)) for v in per_face if len(v) >= min_points]
            if medians:
                offset[axis] = float(np.mean(medians))
        elif len(votes) >= min_points:
            offset[axis] = float(np.median(votes))
    return offset, counts


class FusedModel(KinfuModel):
    name = "fused"

    def __init__(self, compartment: Compartment, params: FusedParams) -> None:
        super().__init__(compartment, params)
        self.tracker = FusedTracker(self.tracker.volume, params)
        self._anchor_cache: tuple[tuple, np.ndarray, dict] | None = None

    requires_pose_hint = True  # the increment of every frame comes from tf
    # its tracking also reads tf and the frame's time: same_path would have to compare those too
    bounded_params: tuple[str, ...] = ()

    def reset(self) -> None:
        super().reset()
        self._anchor_cache = None

    def _anchor(self) -> tuple[np.ndarray, dict]:
        """(T_C_W, what fixed it); computed once per integrated frame count and parameters (outputs ask
        three times)."""
        n = self.tracker.anchor_frames
        if self._anchor_cache is None or self._anchor_cache[0] != (n, self.params):
            T = self.tracker.T_C_W()
            info = {"frames": n}
            p = self.params
            if p.structure_anchor and n:
                points, normals = self.tracker.volume.surface_points()
                offset, counts = structure_offset(points @ T[:3, :3].T + T[:3, 3], normals @ T[:3, :3].T,
                                                  self.compartment, p.structure_window_m, p.structure_min_points,
                                                  travel_axis=self.tracker.travel_axis)
                # Along an axis the depth left to tf for part of the scan, the tracked poses there carry
                # tf's error of that moment, so the faces' offset (seen from a few frames, often only near
                # the pillars) fits those frames, and tf's mean the others: weight by the constrained share.
                weight = 1.0 - self.tracker.degenerate_share if p.structure_weight_by_constraint else np.ones(3)
                offset = offset * weight
                T = geometry.transform(None, offset) @ T
                info.update(structure_offset_m=offset.tolist(), structure_points=counts,
                            structure_weight=weight.tolist(), travel_axis=self.tracker.travel_axis)
            info["T_C_W"] = T.tolist()
            self._anchor_cache = ((n, self.params), T, info)
        return self._anchor_cache[1], self._anchor_cache[2]

    def T_C_W(self) -> np.ndarray:
        return self._anchor()[0]

    def _unobserved_prior(self, D: np.ndarray, observed: np.ndarray) -> np.ndarray:
        """A cell where the scan observed neither a surface nor free space (its lines met only unseen
        voxels, or the inside of a solid) shows the empty compartment, as the structure anchor assumes
        it: the projection's outermost rows and columns touch the boards and pillars (the grid's cells
        [i v, (i + 1) v) put the faces at -x_end, -z_end on their lower edges and x_end, z_end inside
        the last ones), which reach the front side: distance 0 there; the back panel elsewhere. The
        boards' and pillars' front faces are often out of every view (measured: 0.64 % of the
        realistic projections, the larger half of the mismatch)."""
        if not self.params.structure_prior:
            return D
        ring = np.zeros(D.shape, bool)
        ring[[0, -1], :] = ring[:, [0, -1]] = True
        return np.where(ring & ~observed, 0.0, D)

    def summary(self) -> dict:
        """Model-level diagnostics for summary.json: where the anchor put the model, and why."""
        return {"anchor": self._anchor()[1]}

    def integrate(self, frame, T_C_S_hint):
        return self.tracker.process_fused(frame.depth_m, frame.camera, T_C_S_hint, frame.stamp_ns, frame.derived)
