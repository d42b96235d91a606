"""Lost features looked for again: a tracked feature hidden for a while (an occluder passing,
lost frames) comes back when it is visible again.

:class:`RefindLostFeatures` wraps an :class:`relaynav.features.tracking.ImageFeatureTracker`.
Every ``every`` steps, the collineation from the goal image to the live view is fitted on
the features still tracked (the scene is mostly the poster's plane, spec section 1), the
goal image is warped by it into the live view, and each lost feature is aligned there by
KLT from its predicted position (the warped patch looks as the live camera sees it, as the
relay servo finds its sources). A feature is taken back only when found near its
prediction and when its live patch correlates with the warped goal patch (zero-mean
normalized cross-correlation, insensitive to gain and offset): a patch of the occluder
does not.
"""

from __future__ import annotations

import numpy as np


def zncc(a: np.ndarray, b: np.ndarray) -> float:
    """Zero-mean normalized cross-correlation of two equal patches (0 for a flat one)."""
    a = a.astype(float).ravel() - a.mean()
    b = b.astype(float).ravel() - b.mean()
    d = np.sqrt((a @ a) * (b @ b))
    return float(a @ b / d) if d > 1e-6 else 0.0


class RefindLostFeatures:
    """A tracker whose lost features are looked for again (module doc).

    ``found``: how many features were taken back in all; ``tries``: how many were looked for.
    """

    def __init__(self, tracker, every: int = 3, radius_px: float = 3.0, min_zncc: float = 0.85,
                 window_px: int = 15, min_tracked: int = 8):
        self.tracker = tracker
        self.every, self.radius_px, self.min_zncc = int(every), float(radius_px), float(min_zncc)
        self.window_px, self.min_tracked = int(window_px), int(min_tracked)
        self.found = self.tries = 0
        self._step = 0

    def __getattr__(self, name):
        # the wrapped tracker's attributes (pts, valid, x_goal_px, name, lost...)
        return getattr(self.__dict__["tracker"], name)

    def measure(self, T_world_cam=None, frame=None, t_s=None):
        import cv2

        from relaynav.features.tracking import to_gray

        s, v = self.tracker.measure(T_world_cam, frame, t_s)
        self._step += 1
        tr = self.tracker
        if frame is None or tr.goal_gray is None or v.all() or self._step % self.every or v.sum() < self.min_tracked:
            return s, v
        xg = np.asarray(tr.x_goal_px, float)
        G, _ = cv2.findHomography(xg[v], s[v], cv2.RANSAC, 2.0)
        if G is None:
            return s, v
        gray = to_gray(frame.rgb if hasattr(frame, "rgb") else frame)
        h, w = gray.shape
        lost = np.flatnonzero(~v)
        pred = cv2.perspectiveTransform(xg[lost].reshape(-1, 1, 2), G).reshape(-1, 2)
        r = self.window_px // 2 + 2
        inside = (pred[:, 0] >= r) & (pred[:, 0] < w - r) & (pred[:, 1] >= r) & (pred[:, 1] < h - r)
        if not inside.any():
            return s, v
        lost, pred = lost[inside], pred[inside]
        self.tries += len(lost)
        warped = cv2.warpPerspective(tr.goal_gray, G, (w, h), flags=cv2.INTER_LINEAR)
        p0 = pred.astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(warped, gray, p0, p0.copy(), winSize=(self.window_px, self.window_px),
                                             maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                             criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003))
        p1 = p1.reshape(-1, 2).astype(float)
        half = self.window_px // 2
        for i, k in enumerate(lost):
            if st[i, 0] != 1 or np.linalg.norm(p1[i] - pred[i]) > self.radius_px:
                continue
            u, q = np.rint(pred[i]).astype(int), np.rint(p1[i]).astype(int)
            if not (half <= q[0] < w - half and half <= q[1] < h - half):
                continue
            a = warped[u[1] - half:u[1] + half + 1, u[0] - half:u[0] + half + 1]
            b = gray[q[1] - half:q[1] + half + 1, q[0] - half:q[0] + half + 1]
            if a.shape == b.shape and zncc(a, b) >= self.min_zncc:
                tr.pts[k], tr.valid[k] = p1[i], True
                s[k], v[k] = p1[i], True
                self.found += 1
        return s, v


__all__ = ["RefindLostFeatures", "zncc"]
