"""Visual starts for refinement: ORB keypoints of the training frames placed in the map, matched to a query frame
and solved by PnP with RANSAC (OpenCV).

Depth alone cannot place a camera that sees one wall or a floor: the surface leaves a direction of motion free.
The texture on it does not. At map time every training frame of the map contributes its ORB keypoints
(``cv2.ORB``, on the histogram-equalised grey image, so dark frames keep their corners) with the 3D world point of
each, from the frame's registered depth and ground-truth pose. At query time the query's keypoints are matched
(Hamming distance, Lowe's ratio test) against those of the training frames nearest to a start pose, and
``cv2.solvePnPRansac`` (EPnP) gives a camera pose and its inliers, refined by Levenberg-Marquardt on all of them
(``cv2.solvePnPRefineLM``: a pose of the RANSAC sample alone is 3.5 cm off at the median on the rendered test frames,
the refined one 2.3 cm): one more start for
:class:`reloc.refine.refiner.Refiner`, correct along the directions the geometry leaves free. Needs colour
registered to depth (the map's ``color``).
"""

from __future__ import annotations

import numpy as np
import torch

from reloc.common.geometry import matrix_to_pose, pose_to_matrix

__all__ = ["FeatureMatcher", "detect", "keypoints_in_world"]


def _gray(color: np.ndarray) -> np.ndarray:
    """uint8 ``(3, H, W)`` RGB → uint8 ``(H, W)`` histogram-equalised grey."""
    import cv2

    c = np.ascontiguousarray(np.asarray(color, np.uint8).transpose(1, 2, 0))
    return cv2.equalizeHist(cv2.cvtColor(c, cv2.COLOR_RGB2GRAY))


def detect(color: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """ORB keypoints of a uint8 ``(3, H, W)`` image: pixel coordinates ``(M, 2)`` float64 and descriptors
    ``(M, 32)`` uint8 (``M`` ≤ ``n``; both empty when none is found)."""
    import cv2

    kps, desc = cv2.ORB_create(nfeatures=int(n)).detectAndCompute(_gray(color), None)
    if desc is None:
        return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
    return np.array([k.pt for k in kps], np.float64).reshape(-1, 2), desc


def keypoints_in_world(color: np.ndarray, depth: np.ndarray, K: np.ndarray, pose: np.ndarray,
                       n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ORB keypoints of a training frame with valid depth as world points ``(M, 3)`` float32 and their
    descriptors ``(M, 32)``; ``depth`` ``(H, W)`` metres registered to ``color``, ``pose`` camera-to-world."""
    uv, desc = detect(color, n)
    if not len(uv):
        return np.zeros((0, 3), np.float32), desc
    h, w = depth.shape
    ui = np.clip(np.round(uv).astype(np.int64), 0, [w - 1, h - 1])
    z = depth[ui[:, 1], ui[:, 0]].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    cam = np.c_[(uv[ok, 0] - K[0, 2]) / K[0, 0] * z[ok], (uv[ok, 1] - K[1, 2]) / K[1, 1] * z[ok], z[ok]]
    T = pose_to_matrix(torch.as_tensor(np.asarray(pose, np.float64))).numpy()
    return (cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32), desc[ok]


class FeatureMatcher:
    """PnP poses of query frames against the keypoints of a map's training frames.

    ``xyz`` ``(M, 3)`` world points, ``desc`` ``(M, 32)`` ORB descriptors, ``frame`` ``(M,)`` index of the training
    frame (of ``train_poses``) each came from.
    """

    def __init__(self, xyz: np.ndarray, desc: np.ndarray, frame: np.ndarray, n: int = 500, frames: int = 8,
                 ratio: float = 0.8, reprojection_px: float = 3.0, min_inliers: int = 12):
        self.xyz, self.desc, self.frame = np.asarray(xyz, np.float64), np.asarray(desc, np.uint8), np.asarray(frame)
        self.n, self.frames, self.ratio = int(n), int(frames), float(ratio)
        self.reprojection_px, self.min_inliers = float(reprojection_px), int(min_inliers)

    def locate(self, color: np.ndarray, K: np.ndarray, near: np.ndarray) -> tuple[np.ndarray | None, int]:
        """``(camera-to-world pose (7,), PnP inliers)`` of a query frame (uint8 ``(3, H, W)``, intrinsics ``K`` of
        that image) from the keypoints of the training frames ``near`` (indices); ``(None, inliers)`` when fewer
        than ``min_inliers`` agree."""
        import cv2

        sel = np.flatnonzero(np.isin(self.frame, near))
        uv, desc = detect(color, self.n)
        if len(sel) < self.min_inliers or len(uv) < self.min_inliers:
            return None, 0
        pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc, self.desc[sel], k=2)
        good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        if len(good) < self.min_inliers:
            return None, 0
        obj = self.xyz[sel[[m.trainIdx for m in good]]]
        img = uv[[m.queryIdx for m in good]]
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.asarray(K, np.float64), None, iterationsCount=200,
                                                 reprojectionError=self.reprojection_px, flags=cv2.SOLVEPNP_EPNP)
        n_inl = 0 if inl is None else len(inl)
        if not ok or n_inl < self.min_inliers:
            return None, n_inl
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl[:, 0]], img[inl[:, 0]], np.asarray(K, np.float64), None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R.T, -R.T @ tvec[:, 0]  # world-to-camera → camera-to-world
        return matrix_to_pose(torch.from_numpy(T)).numpy(), n_inl
