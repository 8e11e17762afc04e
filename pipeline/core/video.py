"""Encode and decode rollout videos as mp4 (MPEG-4 Part 2, fourcc ``mp4v``) with OpenCV.

A rollout's ``frames`` are exactly ``decode_mp4(video_mp4)``: the pipeline consumes the decoded
frames, never the pre-encoding ones, so what a session stores (the mp4 bytes) reproduces what the
stages saw. Frames are RGB at this API; OpenCV's BGR stays inside this module.
"""

from __future__ import annotations

import os
import tempfile

import cv2
import numpy as np

FOURCC = "mp4v"


def encode_mp4(frames: np.ndarray, fps: float) -> bytes:
    """Encode RGB frames to mp4 bytes.

    Args:
        frames: (T, H, W, 3) uint8 RGB, T >= 1.
        fps: frames per second written into the container.

    Returns:
        The bytes of the mp4 file.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
        raise ValueError(f"frames should have shape (T, H, W, 3) with T >= 1, got {frames.shape}.")
    if frames.dtype != np.uint8:
        raise ValueError(f"frames should be uint8, got {frames.dtype}.")
    if not fps > 0:
        raise ValueError(f"fps should be > 0, got {fps}.")
    _, h, w, _ = frames.shape
    fd, path = tempfile.mkstemp(suffix=".mp4")
    os.close(fd)
    try:
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*FOURCC), float(fps), (w, h))
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV could not open an {FOURCC} writer for {w}x{h}.")
        try:
            for frame in frames:
                writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        with open(path, "rb") as f:
            return f.read()
    finally:
        os.unlink(path)


def _read_rgb(cap: cv2.VideoCapture) -> list[np.ndarray]:
    """Every frame an opened capture yields, as RGB; releases the capture."""
    frames = []
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    return frames


def decode_mp4(data: bytes) -> np.ndarray:
    """Decode mp4 bytes to (T, H, W, 3) uint8 RGB frames; deterministic for the same bytes."""
    if not data:
        raise ValueError("decode_mp4: empty video bytes.")
    fd, path = tempfile.mkstemp(suffix=".mp4")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        cap = cv2.VideoCapture(path)
        if not cap.isOpened():
            raise ValueError("decode_mp4: OpenCV could not open the video.")
        frames = _read_rgb(cap)
    finally:
        os.unlink(path)
    if not frames:
        raise ValueError("decode_mp4: the video holds no decodable frame.")
    return np.stack(frames).astype(np.uint8, copy=False)


def video_fps(data: bytes) -> float:
    """The frame rate stored in mp4 bytes (0.0 when unknown)."""
    fd, path = tempfile.mkstemp(suffix=".mp4")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        cap = cv2.VideoCapture(path)
        try:
            return float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        finally:
            cap.release()
    finally:
        os.unlink(path)


def read_video_file(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """(F, H, W, 3) uint8 RGB frames and the stored fps (0.0 when unknown) of any video OpenCV reads."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise ValueError(f"could not open video {path}")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    frames = _read_rgb(cap)
    if not frames:
        raise ValueError(f"video {path} holds no decodable frame")
    return np.stack(frames), fps
