"""Hardware runs: arm and camera drivers, the marker tracker, calibration, the rig loop and its simulated twin."""
