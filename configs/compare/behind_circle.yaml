# The case docs/paper.md flags: a follower directly behind (phi^d = pi, l^d = 1.5 m) a leader
# that drives a circle (v = 0.2 m/s, w = 0.05 rad/s, radius 4 m).  With e_theta = 0 the
# paper's law leaves e_y' = -w_L e_x + f2 uncorrected, so its follower drifts off the slot.
# Run every law on it: `fleet compare configs/compare/behind_circle.yaml --out runs/bc`.
#
# li_xiao: the paper's gains, constant beta = v_L = 0.2 m/s (bounded, as the proof needs).
# virtual_tracking / desai_lpsi: the project's default gains (fleet/scenario.py).
# Limits: |v| <= 1.2 m/s, |w| <= 5 rad/s (a Pioneer 3-DX-class robot), as in the paper cases.
# Step 0.01 s (100 Hz, what follower processes run); 120 s, a little over a half circle.
name: behind-circle
step: 0.01
duration: 120.0
control:
  law: li_xiao
  gains: {k1: 10.0, k2: 3.9, k3: 1.5}
  beta: {kind: constant, value: 0.2}
  sign: {kind: exact}
  limits: {v_max: 1.2, w_max: 5.0}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion: {kind: constant, v: 0.2, w: 0.05}
  - name: follower
    leader: leader
    offset: {l: 1.5, phi: pi}
    initial_relative: {lx: -2.0, ly: 0.5, e_theta: 0.3}
