# A leader at 2 m/s that stops at once (t = 10 s), its follower 2 m behind with acceleration
# limits: the follower must brake in time and stop at least min_distance short of it.
name: sudden-stop
step: 0.01
duration: 20.0
control:
  law: virtual_tracking
  limits: {v_max: 2.5, w_max: 3.0, a_max: 2.0, alpha_max: 10.0}
safety: {min_distance: 0.5}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion:
      kind: segments
      segments:
        - {duration: 10.0, v: 2.0, w: 0.0}
        - {duration: 10.0, v: 0.0, w: 0.0}
  - {name: follower, leader: leader, offset: {l: 2.0, phi: pi}, initial: {x: -2.0, y: 0.0, theta: 0.0}}
