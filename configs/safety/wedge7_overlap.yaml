# A wedge of 7 whose followers start 0.2 m from their neighbours (inside the 0.5 m safety
# distance): the filter must separate them and then keep every pair at least 0.5 m apart.
name: wedge7-overlap
step: 0.01
duration: 90.0
control:
  law: virtual_tracking
  limits: {v_max: 1.2, w_max: 5.0}
safety: {min_distance: 0.5}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion:
      kind: segments
      segments:
        - {duration: 20.0, v: 0.4, w: 0.0}
        - {duration: 20.0, v: 0.4, w: 0.08}
        - {duration: 20.0, v: 0.4, w: -0.08}
        - {duration: 30.0, v: 0.4, w: 0.0}
  - {name: l1, leader: leader, offset: {l: 1.2, phi: 3*pi/4}, initial: {x: -0.5, y: 0.1, theta: 0.0}}
  - {name: r1, leader: leader, offset: {l: 1.2, phi: -3*pi/4}, initial: {x: -0.5, y: -0.1, theta: 0.0}}
  - {name: l2, leader: l1, offset: {l: 1.2, phi: 3*pi/4}, initial: {x: -0.7, y: 0.1, theta: 0.0}}
  - {name: r2, leader: r1, offset: {l: 1.2, phi: -3*pi/4}, initial: {x: -0.7, y: -0.1, theta: 0.0}}
  - {name: l3, leader: l2, offset: {l: 1.2, phi: 3*pi/4}, initial: {x: -0.9, y: 0.1, theta: 0.0}}
  - {name: r3, leader: r2, offset: {l: 1.2, phi: -3*pi/4}, initial: {x: -0.9, y: -0.1, theta: 0.0}}
