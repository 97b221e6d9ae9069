"""The gyroscope, calibrated as imu_tk does it, with uncertainty: ``motions`` (static poses, the motions
between them, the bias and its drift), ``fit`` (scale and misalignment from the rotations between poses)
and ``imu`` (``fit_imu``: the accelerometer and the gyroscope of one timed session). Imports the readings,
fitting and results layers."""
