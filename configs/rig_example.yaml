# A rig file places the camera for `koopgait simulate --rig FILE` (world frame: z up, metres).
# This one looks across a walk along x from 4 m to the side.
camera:
  position_m: [4.0, -4.0, 1.0]
  yaw_deg: 90.0
  pitch_deg: 5.0
