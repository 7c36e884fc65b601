"""The recording schema (version 1): Rerun entity paths, archetypes and units that every ``.rrd`` follows.

This module is the one definition that the writer (``console.stream``) and the readers (``pipeline``:
``carotid analyze``, review) import, so the two cannot drift apart. ``docs/recording.md`` documents it for
other tools.

Timelines: ``frame`` (sequence: B-mode frame index, from 0) and ``time`` (duration: seconds on the device's
monotonic clock). Per-frame entities are logged with both; high-rate robot telemetry with ``time`` only.

| entity | archetype | unit / content |
|---|---|---|
| ``meta`` (static) | TextDocument | JSON: schema, version, pixel spacing, image size, frame rate, subject id, software version, geometry, calibration, source |
| ``us/bmode`` | Image (L8, raw) | the B-mode frame, lossless: analysis reads this |
| ``us/bmode/detection`` | Boxes2D (XYXY, pixels) | CCA detection box with its score as label; empty when none |
| ``us/bmode/lumen`` | SegmentationImage | CCA lumen mask (class 1), from the segmenter or analysis |
| ``us/bmode/intima_media`` | SegmentationImage | far-wall intima-media mask (class 2) |
| ``us/force_n`` | Scalars | contact force at the frame's time, N |
| ``world/probe`` | Transform3D | ``base_from_probe`` at the frame's time: translation mm, quaternion (x, y, z, w) |
| ``world/probe/plane/image`` | Pinhole (static) + EncodedImage (JPEG) | the image plane placed in 3D, for viewing only (lossy) |
| ``robot/force_n``, ``robot/force_target_n`` | Scalars | measured and target force, N (``time`` only) |
| ``robot/motor_angles_rad`` | Scalars (6) | motor angles, rad |
| ``robot/imu_quat`` | Scalars (4) | IMU orientation (x, y, z, w) |
| ``session/state``, ``session/events`` | TextLog | state machine transitions; clamps, faults, e-stop, operator actions |
| ``session/scan`` (static) | AnyValues | the automatic scan: start_frame, end_frame (-1 while running), target_force_n, x_desire_px |
| ``volume/voxels`` | Boxes3D / Points3D | progressive voxel reconstruction for viewing |
| ``analysis/*`` | various | results of ``carotid analyze`` (IMT per frame, compensated masks, longitudinal view) |
"""

from __future__ import annotations

APPLICATION_ID = "carotid"
SCHEMA_NAME = "carotid-recording"
SCHEMA_VERSION = 1

TIMELINE_FRAME = "frame"
TIMELINE_TIME = "time"

META = "meta"
BMODE = "us/bmode"
DETECTION = "us/bmode/detection"
LUMEN = "us/bmode/lumen"
INTIMA_MEDIA = "us/bmode/intima_media"
FRAME_FORCE = "us/force_n"
PROBE = "world/probe"
PROBE_PLANE = "world/probe/plane"
PROBE_PLANE_IMAGE = "world/probe/plane/image"
ROBOT_FORCE = "robot/force_n"
ROBOT_FORCE_TARGET = "robot/force_target_n"
ROBOT_MOTORS = "robot/motor_angles_rad"
ROBOT_IMU = "robot/imu_quat"
SESSION_STATE = "session/state"
SESSION_EVENTS = "session/events"
SCAN = "session/scan"  # static AnyValues: start_frame, end_frame, target_force_n, x_desire_px of the automatic scan
VOLUME = "volume/voxels"
ANALYSIS = "analysis"

CLASS_LUMEN = 1
CLASS_INTIMA_MEDIA = 2
