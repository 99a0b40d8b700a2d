"""Import (and export) camera intrinsics written by other tools, into the project's calibration file.

- UMI's intrinsics JSON (written by OpenImuCameraCalibrator, read by UMI's
  ``umi/common/cv_util.parse_fisheye_intrinsics``), e.g. ``example/calibration/gopro_intrinsics_2_7k.json``::

      {"intrinsic_type": "FISHEYE", "image_width": 2704, "image_height": 2028,
       "intrinsics": {"focal_length": 796.9, "aspect_ratio": 1.0029, "principal_pt_x": 1354.4,
                      "principal_pt_y": 1011.5, "skew": 0.0, "radial_distortion_1": -0.0219, ... _4},
       "final_reproj_error": 0.29, "fps": 59.94, "nr_calib_images": 59}

  The model is OpenCV's fisheye (Kannala-Brandt, four coefficients) in OpenCV's pixel convention.
  The calibrator's camera has fy = focal_length × aspect_ratio; UMI's own parser ignores the aspect
  ratio and uses fy = fx. ``aspect="file"`` (default) honours the file, ``aspect="umi"`` reproduces
  UMI's reading exactly (use it to match a policy trained on UMI's pipeline).
- OpenCV ``cv::FileStorage`` files (YAML or XML), as written by OpenCV's calibration samples, by
  ``cv2.FileStorage`` or by ROS ``camera_calibration`` (camera_info YAML): the matrix under
  ``camera_matrix`` / ``Camera_Matrix`` / ``K`` / ``cameraMatrix``, the coefficients under
  ``distortion_coefficients`` / ``Distortion_Coefficients`` / ``D`` / ``dist_coeffs`` / ``distCoeffs``,
  the size from ``image_width`` + ``image_height`` or ``image_size`` / ``imageSize``; the model from
  ``distortion_model`` (``fisheye``/``equidistant``/``kannala_brandt`` → fisheye; ``plumb_bob``/
  ``rational_polynomial``/``radtan`` → pinhole) or ``fisheye_model`` (0/1). Where the file does not say,
  pass ``model=``; four coefficients are ambiguous (fisheye k1..k4 or pinhole k1 k2 p1 p2).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.camera_model import (
    MAX_FILE_BYTES,
    CalibrationError,
    CameraCalibration,
    FisheyeCamera,
    PinholeCamera,
    load_calibration,
)

FISHEYE_NAMES = {"fisheye", "equidistant", "kannala_brandt", "kannala-brandt", "kb4", "opencv_fisheye"}
PINHOLE_NAMES = {"plumb_bob", "rational_polynomial", "radtan", "pinhole", "brown", "opencv"}


def _read_text(path: Path) -> str:
    try:
        size = path.stat().st_size
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read: {e.strerror or e}") from None
    if size > MAX_FILE_BYTES:
        raise CalibrationError(f"{path}: {size} bytes, more than the {MAX_FILE_BYTES} allowed")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{path}: cannot read: {e}") from None


def _num(d: dict[str, Any], key: str, where: str) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CalibrationError(f"{where}: {key} must be a finite number, got {v!r:.40}")
    return float(v)


# -- UMI --------------------------------------------------------------------------------------------
def from_umi_dict(d: Any, aspect: str = "file") -> CameraCalibration:
    if not isinstance(d, dict):
        raise CalibrationError("UMI intrinsics: expected a JSON object")
    kind = d.get("intrinsic_type")
    if kind != "FISHEYE":
        raise CalibrationError(f"UMI intrinsics: intrinsic_type {kind!r:.30} is not supported (only FISHEYE)")
    intr = d.get("intrinsics")
    if not isinstance(intr, dict):
        raise CalibrationError("UMI intrinsics: 'intrinsics' must be an object")
    for key in ("image_width", "image_height"):
        v = d.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise CalibrationError(f"UMI intrinsics: {key} must be an integer")
    if aspect not in ("file", "umi"):
        raise ValueError("aspect must be 'file' or 'umi'")
    f = _num(intr, "focal_length", "UMI intrinsics")
    ar = _num(intr, "aspect_ratio", "UMI intrinsics") if "aspect_ratio" in intr else 1.0
    skew = _num(intr, "skew", "UMI intrinsics") if "skew" in intr else 0.0
    cx = _num(intr, "principal_pt_x", "UMI intrinsics")
    cy = _num(intr, "principal_pt_y", "UMI intrinsics")
    D = [_num(intr, f"radial_distortion_{i}", "UMI intrinsics") for i in range(1, 5)]
    fy = f * ar if aspect == "file" else f
    K = np.array([[f, skew if aspect == "file" else 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    cam = FisheyeCamera(K, np.array(D), d["image_width"], d["image_height"])
    meta: dict[str, Any] = {"imported_from": "umi", "aspect": aspect}
    for k in ("fps", "nr_calib_images", "stabelized"):
        if k in d and isinstance(d[k], int | float | bool):
            meta[k] = d[k]
    rms = d.get("final_reproj_error")
    return CameraCalibration(camera=cam, name="wrist", meta=meta,
                             rms_px=float(rms) if isinstance(rms, int | float) and not isinstance(rms, bool)
                             and math.isfinite(rms) else None)


def import_umi(path: str | Path, aspect: str = "file") -> CameraCalibration:
    p = Path(path)
    try:
        d = json.loads(_read_text(p))
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{p}: not valid JSON: {e}") from None
    try:
        cal = from_umi_dict(d, aspect)
    except CalibrationError as e:
        raise CalibrationError(f"{p}: {e}") from None
    cal.meta["source"] = str(p)
    return cal


def to_umi_dict(cal: CameraCalibration) -> dict[str, Any]:
    """Our fisheye calibration in UMI's format (so UMI's pipeline can use an egoguide calibration)."""
    cam = cal.camera
    if cam.model != "fisheye":
        raise CalibrationError("only a fisheye calibration can be written in UMI's format")
    K = cam.K
    return {
        "final_reproj_error": float(cal.rms_px) if cal.rms_px is not None else 0.0,
        "fps": float(cal.meta.get("fps", 0.0)) if isinstance(cal.meta.get("fps"), int | float) else 0.0,
        "image_height": int(cam.height), "image_width": int(cam.width), "intrinsic_type": "FISHEYE",
        "intrinsics": {
            "aspect_ratio": float(K[1, 1] / K[0, 0]), "focal_length": float(K[0, 0]),
            "principal_pt_x": float(K[0, 2]), "principal_pt_y": float(K[1, 2]),
            **{f"radial_distortion_{i + 1}": float(cam.D[i]) for i in range(4)}, "skew": float(K[0, 1]),
        },
        "nr_calib_images": int(cal.meta.get("views_used", 0)) if isinstance(cal.meta.get("views_used"), int) else 0,
        "stabelized": False,
    }


# -- OpenCV FileStorage / ROS camera_info --------------------------------------------------------------
_K_KEYS = ("camera_matrix", "Camera_Matrix", "K", "cameraMatrix", "intrinsic_matrix", "M")
_D_KEYS = ("distortion_coefficients", "Distortion_Coefficients", "D", "dist_coeffs", "distCoeffs",
           "distortion", "dist")


def _from_mapping(get: Any, model: str | None, size: tuple[int, int] | None, where: str) -> CameraCalibration:
    """Shared by both readers: ``get(key)`` returns a numpy array, a number, a string or None."""
    K = next((get(k) for k in _K_KEYS if get(k) is not None), None)
    D = next((get(k) for k in _D_KEYS if get(k) is not None), None)
    if K is None:
        raise CalibrationError(f"{where}: no camera matrix (looked for {', '.join(_K_KEYS)})")
    K = np.asarray(K, dtype=np.float64)
    if K.size != 9:
        raise CalibrationError(f"{where}: the camera matrix has {K.size} numbers, not 9")
    K = K.reshape(3, 3)
    D = np.zeros(0) if D is None else np.asarray(D, dtype=np.float64).reshape(-1)
    w = h = None
    if size is not None:
        w, h = size
    else:
        iw, ih = get("image_width"), get("image_height")
        if iw is not None and ih is not None:
            w, h = int(iw), int(ih)
        else:
            s = next((get(k) for k in ("image_size", "imageSize", "resolution") if get(k) is not None), None)
            if s is not None and np.asarray(s).size == 2:
                w, h = (int(x) for x in np.asarray(s).reshape(-1))
    if w is None or h is None:
        raise CalibrationError(f"{where}: no image size in the file; give it (--size WxH)")
    name = None
    dm = get("distortion_model")
    if isinstance(dm, str) and dm.strip():
        dml = dm.strip().lower()
        if dml in FISHEYE_NAMES:
            name = "fisheye"
        elif dml in PINHOLE_NAMES:
            name = "pinhole"
        else:
            raise CalibrationError(f"{where}: distortion_model {dm!r} is not supported")
    fm = get("fisheye_model")
    if name is None and fm is not None and not isinstance(fm, str):
        name = "fisheye" if float(fm) else "pinhole"
    if model is not None:
        if name is not None and name != model:
            raise CalibrationError(f"{where}: the file says {name}, not {model}")
        name = model
    if name is None:
        if D.size == 4:
            raise CalibrationError(f"{where}: 4 distortion coefficients could be fisheye (k1..k4) or pinhole "
                                   "(k1 k2 p1 p2) and the file does not say: give the model (--model)")
        name = "pinhole"
    try:
        if name == "fisheye":
            cam: FisheyeCamera | PinholeCamera = FisheyeCamera(K, D[:4] if D.size >= 4 else D, w, h)
            if D.size > 4 and np.any(D[4:] != 0):
                raise CalibrationError(f"{where}: a fisheye model has 4 coefficients, the file has {D.size}")
        else:
            if D.size > 8:
                if np.any(D[8:] != 0):
                    raise CalibrationError(f"{where}: thin-prism/tilt coefficients (beyond 8) are not supported")
                D = D[:8]
            cam = PinholeCamera(K, D, w, h)
    except CalibrationError:
        raise
    except ValueError as e:
        raise CalibrationError(f"{where}: {e}") from None
    rms = next((get(k) for k in ("avg_reprojection_error", "Avg_Reprojection_Error", "rms") if get(k) is not None),
               None)
    cam_name = get("camera_name")
    return CameraCalibration(camera=cam, name=cam_name if isinstance(cam_name, str) else "",
                             rms_px=float(rms) if isinstance(rms, int | float) else None,
                             meta={"imported_from": "opencv", "source": where})


def import_opencv(path: str | Path, model: str | None = None, size: tuple[int, int] | None = None
                  ) -> CameraCalibration:
    """Read a cv::FileStorage YAML/XML file (or a ROS camera_info YAML)."""
    import cv2

    p = Path(path)
    text = _read_text(p)
    where = str(p)
    if model not in (None, "fisheye", "pinhole"):
        raise ValueError("model must be 'fisheye' or 'pinhole'")
    fs = None
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_AUTO)
        opened = fs.isOpened() and fs.root().isMap()
    except cv2.error:
        opened = False
    if opened:
        assert fs is not None

        def get(key: str) -> Any:
            n = fs.getNode(key)
            if n.empty() or n.isNone():
                return None
            if n.isString():
                return n.string()
            if n.isInt() or n.isReal():
                return n.real()
            if n.isMap() and not n.getNode("data").empty():
                if not n.getNode("dt").empty():
                    return n.mat()
                # {rows, cols, data: [...]} without a type tag (ROS camera_info read as YAML 1.2)
                data = n.getNode("data")
                vals = np.array([data.at(i).real() for i in range(data.size())])
                rows, cols = n.getNode("rows"), n.getNode("cols")
                if not rows.empty() and not cols.empty() and int(rows.real()) * int(cols.real()) == vals.size:
                    return vals.reshape(int(rows.real()), int(cols.real()))
                return vals
            if n.isSeq():
                return np.array([n.at(i).real() for i in range(n.size())])
            m = n.mat()
            return m

        try:
            return _from_mapping(get, model, size, where)
        finally:
            fs.release()
    # Plain YAML (ROS camera_info has no %YAML header, which FileStorage needs).
    try:
        import yaml
    except ImportError:
        raise CalibrationError(f"{where}: not a file OpenCV can read, and PyYAML is not installed") from None
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{where}: not valid YAML: {e}") from None
    if not isinstance(d, dict):
        raise CalibrationError(f"{where}: expected a mapping at the top level")

    def yget(key: str) -> Any:
        v = d.get(key)
        if isinstance(v, dict) and "data" in v:
            return np.asarray(v["data"], dtype=np.float64)
        if isinstance(v, list):
            return np.asarray(v, dtype=np.float64)
        return v

    return _from_mapping(yget, model, size, where)


def write_opencv(path: str | Path, cal: CameraCalibration) -> Path:
    """Our calibration as a cv::FileStorage file (YAML or XML by the extension)."""
    import cv2

    p = Path(path)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(cal.camera.width))
        fs.write("image_height", int(cal.camera.height))
        fs.write("distortion_model", "fisheye" if cal.camera.model == "fisheye" else "plumb_bob")
        fs.write("camera_matrix", np.asarray(cal.camera.K, dtype=np.float64))
        fs.write("distortion_coefficients", np.asarray(cal.camera.D, dtype=np.float64).reshape(1, -1))
        if cal.rms_px is not None:
            fs.write("avg_reprojection_error", float(cal.rms_px))
    finally:
        fs.release()
    return p


def import_any(path: str | Path, *, model: str | None = None, size: tuple[int, int] | None = None,
               aspect: str = "file") -> CameraCalibration:
    """By content: an egoguide file, UMI's JSON, else an OpenCV/ROS YAML or XML file."""
    p = Path(path)
    text = _read_text(p)
    if text.lstrip().startswith("{"):
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{p}: not valid JSON: {e}") from None
        if isinstance(d, dict) and d.get("format") == "egoguide-camera":
            return load_calibration(p)
        if isinstance(d, dict) and "intrinsic_type" in d:
            return import_umi(p, aspect)
        raise CalibrationError(f"{p}: a JSON file that is neither an egoguide calibration nor UMI's intrinsics")
    return import_opencv(p, model, size)
