# A leader circling at 1.1 m/s on a 3 m radius with an inner and an outer follower 1.2 m to
# either side: the outer slot moves at 1.1 * 4.2 / 3 = 1.54 m/s, more than v_max = 1.2 m/s
# (reported as slot_unreachable); the inner one must not be hit on the way.
name: fast-circle
step: 0.01
duration: 60.0
control:
  law: li_xiao
  beta: {kind: f1}
  limits: {v_max: 1.2, w_max: 5.0}
safety: {min_distance: 0.5}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion: {kind: constant, v: 1.1, w: 0.36666666666666664}
  - {name: inner, leader: leader, offset: {l: 1.2, phi: pi/2}, initial: {x: -1.5, y: 0.3, theta: 0.0}}
  - {name: outer, leader: leader, offset: {l: 1.2, phi: -pi/2}, initial: {x: -1.5, y: -0.3, theta: 0.0}}
