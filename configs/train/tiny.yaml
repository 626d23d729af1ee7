# A training run of a few seconds (smoke tests, CI): two participants, two tests, fewer rotations.
learning:
  data:
    tests: [10mwt, 5xsts]
    train_participants: [1, 2]
    held_out_participants: [1001, 1001]
  koopman:
    rotations: 4
    rotation_step_deg: 90.0
  contact:
    max_samples: 20000
  stgcn:
    channels: [16, 32]
    epochs: 4
    samples_per_epoch: 8192
    batch_size: 64
    lr: 5.0e-3
    threads: 1
