# Two followers of one leader that start on the wrong sides: each slot is on the other's side,
# so their paths cross right behind the leader.
name: crossing
step: 0.01
duration: 60.0
control:
  law: virtual_tracking
  limits: {v_max: 1.2, w_max: 5.0}
safety: {min_distance: 0.5}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion: {kind: constant, v: 0.3, w: 0.0}
  - {name: a, leader: leader, offset: {l: 1.5, phi: 3*pi/4}, initial: {x: -1.5, y: -1.2, theta: 0.0}}
  - {name: b, leader: leader, offset: {l: 1.5, phi: -3*pi/4}, initial: {x: -1.5, y: 1.2, theta: 0.0}}
