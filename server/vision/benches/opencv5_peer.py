"""OpenCV 5.1 as the tracking baseline of `benches/against_opencv5.rs`: plain ArUco detection with
sub-pixel corner refinement and one `solvePnP(SOLVEPNP_IPPE_SQUARE)` per configured marker, on
the benchmark's own frames.

The benchmark drives it over stdin/stdout, one JSON object a line, so that the tracker and this
baseline take turns frame by frame and see the same load:

- `{"scene": {...}}` loads a scene's frames (raw 8-bit grey files `NNNNN.gray` in `dir`) into
  memory and answers `{"loaded": N}`; reading files is not timed.
- `{"frame": I}` detects and estimates poses on frame I and answers the time taken
  (`perf_counter_ns` around `detectMarkers` and around the pose loop) and every configured
  marker found, with its corners (OpenCV's convention: pixel centres at integers) and pose.
- `{"quit": true}` ends it.

The first line it writes names the OpenCV version and its thread count.
"""

import json
import sys
import time

import cv2
import numpy as np


def marker_object_points(edge_mm):
    """Corners of a square marker in its own frame (top-left, top-right, bottom-right,
    bottom-left; x right, y up), as `SOLVEPNP_IPPE_SQUARE` requires."""
    h = edge_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float64)


class Scene:
    def __init__(self, spec):
        self.width = int(spec["width"])
        self.height = int(spec["height"])
        fx, fy, cx, cy = spec["camera_matrix"]
        self.camera_matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.distortion = np.zeros(5)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec["dictionary"]))
        parameters = cv2.aruco.DetectorParameters()
        parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(dictionary, parameters)
        self.edge_mm = {int(m["id"]): float(m["edge_mm"]) for m in spec["markers"]}
        self.object_points = {i: marker_object_points(e) for i, e in self.edge_mm.items()}
        self.frames = []
        for i in range(int(spec["frames"])):
            with open(f"{spec['dir']}/{i:05d}.gray", "rb") as f:
                data = f.read()
            if len(data) != self.width * self.height:
                raise ValueError(f"frame {i}: {len(data)} bytes, expected {self.width * self.height}")
            self.frames.append(np.frombuffer(data, dtype=np.uint8).reshape(self.height, self.width))

    def frame(self, index):
        image = self.frames[index]
        t0 = time.perf_counter_ns()
        corners, ids, _rejected = self.detector.detectMarkers(image)
        t1 = time.perf_counter_ns()
        found = []
        if ids is not None:
            for quad, marker_id in zip(corners, np.asarray(ids).reshape(-1)):
                marker_id = int(marker_id)
                if marker_id not in self.object_points:
                    continue
                image_points = quad.reshape(4, 2).astype(np.float64)
                ok, rvec, tvec = cv2.solvePnP(
                    self.object_points[marker_id],
                    image_points,
                    self.camera_matrix,
                    self.distortion,
                    flags=cv2.SOLVEPNP_IPPE_SQUARE,
                )
                found.append(
                    {
                        "id": marker_id,
                        "corners": image_points.tolist(),
                        "pose": bool(ok),
                        "rvec": np.asarray(rvec).reshape(-1).tolist(),
                        "tvec_mm": np.asarray(tvec).reshape(-1).tolist(),
                    }
                )
        t2 = time.perf_counter_ns()
        return {
            "frame": index,
            "detect_us": (t1 - t0) / 1000.0,
            "pose_us": (t2 - t1) / 1000.0,
            "total_us": (t2 - t0) / 1000.0,
            "markers": found,
        }


def main():
    out = sys.stdout
    out.write(json.dumps({"opencv": cv2.__version__, "threads": cv2.getNumThreads()}) + "\n")
    out.flush()
    scene = None
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        request = json.loads(line)
        try:
            if "scene" in request:
                scene = Scene(request["scene"])
                answer = {"loaded": len(scene.frames)}
            elif "frame" in request:
                if scene is None:
                    raise ValueError("no scene loaded")
                answer = scene.frame(int(request["frame"]))
            elif request.get("quit"):
                return
            else:
                raise ValueError(f"unknown request {line[:80]!r}")
        except Exception as e:  # the benchmark reports it and stops
            answer = {"error": f"{type(e).__name__}: {e}"}
        out.write(json.dumps(answer) + "\n")
        out.flush()


if __name__ == "__main__":
    main()
