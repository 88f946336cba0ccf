"""Sinks read a finished run and never change it: files (``files``), the run report
(``report``), overlays shared by video and recording (``overlay``), the video
(``render``) and the rerun recording (``rerun_sink``)."""
