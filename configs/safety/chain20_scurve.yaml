# A chain of 20 following an S-curve leader, each follower 1 m behind its predecessor: the error
# that grows down the chain must not bring any two robots (not only neighbours in the chain) together.
name: chain20-scurve
step: 0.01
duration: 120.0
control:
  law: virtual_tracking
  limits: {v_max: 1.2, w_max: 5.0}
safety: {min_distance: 0.5}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion:
      kind: segments
      repeat: true
      segments:
        - {duration: 10.0, v: 0.5, w: 0.0}
        - {duration: 10.0, v: 0.5, w: 0.3}
        - {duration: 10.0, v: 0.5, w: -0.3}
  - {name: f1, leader: leader, offset: {l: 1.0, phi: pi}, initial: {x: -1.0, y: 0.0, theta: 0.0}}
  - {name: f2, leader: f1, offset: {l: 1.0, phi: pi}, initial: {x: -2.0, y: 0.0, theta: 0.0}}
  - {name: f3, leader: f2, offset: {l: 1.0, phi: pi}, initial: {x: -3.0, y: 0.0, theta: 0.0}}
  - {name: f4, leader: f3, offset: {l: 1.0, phi: pi}, initial: {x: -4.0, y: 0.0, theta: 0.0}}
  - {name: f5, leader: f4, offset: {l: 1.0, phi: pi}, initial: {x: -5.0, y: 0.0, theta: 0.0}}
  - {name: f6, leader: f5, offset: {l: 1.0, phi: pi}, initial: {x: -6.0, y: 0.0, theta: 0.0}}
  - {name: f7, leader: f6, offset: {l: 1.0, phi: pi}, initial: {x: -7.0, y: 0.0, theta: 0.0}}
  - {name: f8, leader: f7, offset: {l: 1.0, phi: pi}, initial: {x: -8.0, y: 0.0, theta: 0.0}}
  - {name: f9, leader: f8, offset: {l: 1.0, phi: pi}, initial: {x: -9.0, y: 0.0, theta: 0.0}}
  - {name: f10, leader: f9, offset: {l: 1.0, phi: pi}, initial: {x: -10.0, y: 0.0, theta: 0.0}}
  - {name: f11, leader: f10, offset: {l: 1.0, phi: pi}, initial: {x: -11.0, y: 0.0, theta: 0.0}}
  - {name: f12, leader: f11, offset: {l: 1.0, phi: pi}, initial: {x: -12.0, y: 0.0, theta: 0.0}}
  - {name: f13, leader: f12, offset: {l: 1.0, phi: pi}, initial: {x: -13.0, y: 0.0, theta: 0.0}}
  - {name: f14, leader: f13, offset: {l: 1.0, phi: pi}, initial: {x: -14.0, y: 0.0, theta: 0.0}}
  - {name: f15, leader: f14, offset: {l: 1.0, phi: pi}, initial: {x: -15.0, y: 0.0, theta: 0.0}}
  - {name: f16, leader: f15, offset: {l: 1.0, phi: pi}, initial: {x: -16.0, y: 0.0, theta: 0.0}}
  - {name: f17, leader: f16, offset: {l: 1.0, phi: pi}, initial: {x: -17.0, y: 0.0, theta: 0.0}}
  - {name: f18, leader: f17, offset: {l: 1.0, phi: pi}, initial: {x: -18.0, y: 0.0, theta: 0.0}}
  - {name: f19, leader: f18, offset: {l: 1.0, phi: pi}, initial: {x: -19.0, y: 0.0, theta: 0.0}}
