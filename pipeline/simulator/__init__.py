"""The clinical-test simulator: motion, IMUs, D435 depth (Open3D ray casting) and OpenPose keypoints.

Motion is generated on a dense 600 Hz clock, which every sensor rate divides (truth 200 Hz, IMU
120 Hz, camera 30 Hz), and each sensor samples it by index.
"""

DENSE_RATE_HZ = 600.0
