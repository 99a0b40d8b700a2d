"""Calibration maths and tools: fisheye intrinsics, controller-to-gripper hand-eye, egocentric camera
extrinsics, clock and camera-to-pose latency (``egoguide calibrate ...``, docs/calibration.md).

Modules (import them directly; nothing heavy is imported here, so the CLI stays fast):

- ``boards``: ChArUco / checkerboard specs and corner detection;
- ``fisheye``: ``calibrate_fisheye`` (OpenCV's fisheye model, per-view errors, outlier views dropped),
  ``Coverage`` (image regions and tilts seen so far, for guided capture);
- ``pose``: board pose through any camera model, SO(3)/SE(3) helpers;
- ``extrinsics``: ``hand_eye`` (A X = Z B, eye-in-hand), ``robot_world`` (eye-to-hand), transform files;
- ``latency``: motion signals, ``estimate_delay`` (cross-correlation, sub-sample peak), clock statistics,
  the latency file the edge loads (``camera_delay_ns``);
- ``importers``: UMI's intrinsics JSON, OpenCV FileStorage / ROS camera_info files;
- ``sources``: recordings (image folders, session logs, live EdgeFrames);
- ``synthetic``: board images rendered through a camera model, with a known ground truth.
"""
