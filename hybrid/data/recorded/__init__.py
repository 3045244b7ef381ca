"""Recorded traffic: highD (``highd``; its files, ``highd_format``) and NGSIM (``ngsim``) read into a ``Dataset``, and
a ``Dataset`` written in highD's format (``highd_export``; where it puts the vehicles, ``highd_layout``). What the
readers share: ``tables`` (reading a file's columns, with checks), ``episodes`` (per-episode arrays),
``kinematics`` (heading, body velocities, yaw rate), ``lanes``, ``lane_change_labels`` (the recorded lane changes
and their KEEP/CHANGE labels), ``neighbours`` (the eight slots), ``frame_columns`` (the ego's columns)."""
