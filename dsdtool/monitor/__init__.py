"""The deployment side: ``dsdtool monitor`` (a depth network and a fitted detector on a live
stream, with a threshold from ID validation data and an alarm rule) and ``dsdtool export``
(the network and the detector as one ONNX / TorchScript module).

Modules: ``alarms`` (k-of-n, CUSUM), ``model`` (the detector and its operating threshold),
``source`` (folders, globs, videos, cameras), ``scorer`` (one frame, the PyTorch path),
``frames_out`` (the frame loop and its outputs), ``truth`` (per-frame ground truth),
``safety`` (detection delay, false alarms, Safety Gain / Residual Hazard / Availability Cost),
``records`` (the files appended as it goes), ``run`` (``run_monitor``), and the exported path:
``export`` (``dsdtool export``), ``heads`` (each detector's score as a torch head),
``exported_file`` (reading a file back) and ``onnx_engine`` (``monitor --model FILE.onnx``).
"""
