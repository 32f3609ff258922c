"""What a user reads: ``siloflow analyze`` (analysis.json, analysis.npz and figures of one
trajectory), the calibration of the cheap models to a reference run, and ``siloflow compare``
(three models side by side in report.md / report.html)."""
