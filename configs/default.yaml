# koopgait default configuration. Every key is documented in pipeline/config.py; unknown keys are errors.
simulator:
  camera:
    width_px: 848
    height_px: 480
    fx_px: 424.0
    fy_px: 424.0
    rate_hz: 30.0
    baseline_m: 0.05
    subpixel_px: 0.08
    disparity_step_px: 0.03125
    noise_correlation_px: 1.5
    range_max_m: 12.0
    fill_falloff_start_m: 10.0
    hole_probability: 0.01
    grazing_hole_cos: 0.15
    flying_pixel_probability: 0.3
    edge_jump_m: 0.3
    height_m: 1.0
    pitch_deg: 5.0
  imu:
    rate_hz: 120.0
    gyro_noise_density_deg_s_rt_hz: 0.01
    soft_tissue_factor: 5.0
    gyro_bias_deg_h: 10.0
    gyro_bias_walk_deg_s_rt_s: 0.0005
    acc_noise_density_ug_rt_hz: 200.0
    acc_bias_m_s2: 0.02
    misalignment_max_deg: 15.0
    clock_offset_max_s: 0.05
    surface_offset_m: 0.05
  keypoints:
    pixel_noise_near_px: 2.0
    pixel_noise_far_px: 5.0
    far_distance_m: 12.0
    joint_offset_m: 0.02
    miss_probability: 0.02
    swap_probability: 0.005
    swap_frames_max: 4
  gait:
    stature_m:
    - 1.5
    - 1.9
    speed_m_s:
    - 0.5
    - 1.5
    cadence_steps_min:
    - 80.0
    - 120.0
    step_width_m:
    - 0.08
    - 0.12
    asymmetry:
    - 0.0
    - 0.1
    stance_fraction: 0.6
    truth_rate_hz: 200.0
    seat_height_m: 0.45
    transition_s:
    - 1.5
    - 3.0
perception:
  depth: {}
  keypoints: {}
  imu: {}
learning: {}
