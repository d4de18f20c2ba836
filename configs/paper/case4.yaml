# Li & Xiao, Section 4, case 4 (Figs. 8-9): leader on a circle, phi^d rotating at 0.2 pi rad/s.
# Gains k1 = 10, k2 = 3.9, k3 = 1.5 and l^d = 2.0 m as in the paper; leader speeds and
# initial conditions (l_x, l_y, e_theta) as the paper states them.
# The paper gives only the rate of phi^d for this case, not its start; we start it at
# 7*pi/4, case 1's value, so the follower starts 0.5-1.8 m from its slot as in the other cases.
#
# beta: the paper leaves it open ("a constant or bounded function", or eq. 42).  We use
# the constant beta = v_L = 0.15 m/s: it is the speed the follower needs in steady state
# on a line, and it is bounded, which the proof (41) requires.  eq. (42) is unbounded (its
# denominator crosses 0); run it with `bench/paper_table.py`, which swaps beta and reports both.
#
# limits: none, as in the paper (its proof and its simulations have no saturation).  With
# this bounded beta the law stays bounded by itself: peak |w| about 12-14 rad/s (k1 e_theta
# = 10.5 rad/s at the start) and peak |v| 1.7-4.8 m/s in the first seconds, more than most
# robots can do.  `bench/paper_table.py` also runs each case with |v| <= 1.2 m/s,
# |w| <= 5 rad/s (a Pioneer 3-DX-class robot), which eq. (42) cannot do without.
name: paper-case4
step: 0.001        # s; the control law runs every step
duration: 60.0     # s
# The paper's cases run without the safety filter: they reproduce the paper, whose law has none
# (so case 3 parks its follower 2 cm from its leader; with the filter on it stays at min_distance).
safety: {enabled: false}
control:
  law: li_xiao
  gains: {k1: 10.0, k2: 3.9, k3: 1.5}
  beta: {kind: constant, value: 0.15}
  sign: {kind: exact}
  limits: {}         # no saturation (see above)
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion: {kind: constant, v: 0.15, w: 0.1*pi}
  - name: follower
    leader: leader
    offset: {l: 2.0, phi: 7*pi/4, phi_rate: 0.2*pi}
    initial_relative: {lx: 1.0, ly: -0.5, e_theta: pi/3}
