# koopgait depth noise model: single-pixel RMS depth error along the optical axis,
# sigma_m(z) = a_m + b z + c_per_m z^2 (z and sigma in metres).
a_m: 6.106590576855563e-05
b: 3.542478502508106e-29
c_per_m: 0.003800879435134631
range_m:
- 1.0
- 10.015
source: 'Intel RealSense D435 at 848x480, simulated: koopgait simulate --scene wall --distances
  1,1.5,...,10 --frames-per-distance 5 --seed 7, then koopgait calibrate-depth (95 frames)'
