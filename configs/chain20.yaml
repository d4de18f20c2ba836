# A chain of 20 following an S-curve leader: f1 follows leader, f2 follows f1, ..., each 1.5 m
# straight behind the robot it follows.  The leader drives at 0.5 m/s: 10 s straight, three
# left-right swings of +-0.15 rad/s for 10 s each (about 86 degrees), then 40 s straight, so the
# tail (the last 20 %) is on the straight.  Limits of a small indoor rover: |v| <= 1.2 m/s,
# |w| <= 2 rad/s, |dv/dt| <= 1.5 m/s^2, |dw/dt| <= 6 rad/s^2.
#
# Slots are placed on each predecessor's reference and read along the trail it drove
# (formation: reference, frame path; docs/chains.md): every follower then peaks at the first
# follower's 0.08 m.  The paper's way (reference: pose, frame: body) grows to ~3 m down the chain:
#   fleet sim configs/chain20.yaml --out runs/c20
#   python bench/chains.py                                  # every mode, law and length
name: chain20
step: 0.01
duration: 110.0
control:
  law: virtual_tracking
  limits: {v_max: 1.2, w_max: 2.0, a_max: 1.5, alpha_max: 6.0}
safety: {min_distance: 0.5}
formation: {reference: reference, frame: path}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion:
      kind: segments
      segments:
        - {duration: 10.0, v: 0.5, w: 0.0}
        - {duration: 10.0, v: 0.5, w: 0.15}
        - {duration: 10.0, v: 0.5, w: -0.15}
        - {duration: 10.0, v: 0.5, w: 0.15}
        - {duration: 10.0, v: 0.5, w: -0.15}
        - {duration: 10.0, v: 0.5, w: 0.15}
        - {duration: 10.0, v: 0.5, w: -0.15}
        - {duration: 40.0, v: 0.5, w: 0.0}
  - {name: f1, leader: leader, offset: {l: 1.5, phi: pi}, initial: {x: -1.5, y: 0.0, theta: 0.0}}
  - {name: f2, leader: f1, offset: {l: 1.5, phi: pi}, initial: {x: -3.0, y: 0.0, theta: 0.0}}
  - {name: f3, leader: f2, offset: {l: 1.5, phi: pi}, initial: {x: -4.5, y: 0.0, theta: 0.0}}
  - {name: f4, leader: f3, offset: {l: 1.5, phi: pi}, initial: {x: -6.0, y: 0.0, theta: 0.0}}
  - {name: f5, leader: f4, offset: {l: 1.5, phi: pi}, initial: {x: -7.5, y: 0.0, theta: 0.0}}
  - {name: f6, leader: f5, offset: {l: 1.5, phi: pi}, initial: {x: -9.0, y: 0.0, theta: 0.0}}
  - {name: f7, leader: f6, offset: {l: 1.5, phi: pi}, initial: {x: -10.5, y: 0.0, theta: 0.0}}
  - {name: f8, leader: f7, offset: {l: 1.5, phi: pi}, initial: {x: -12.0, y: 0.0, theta: 0.0}}
  - {name: f9, leader: f8, offset: {l: 1.5, phi: pi}, initial: {x: -13.5, y: 0.0, theta: 0.0}}
  - {name: f10, leader: f9, offset: {l: 1.5, phi: pi}, initial: {x: -15.0, y: 0.0, theta: 0.0}}
  - {name: f11, leader: f10, offset: {l: 1.5, phi: pi}, initial: {x: -16.5, y: 0.0, theta: 0.0}}
  - {name: f12, leader: f11, offset: {l: 1.5, phi: pi}, initial: {x: -18.0, y: 0.0, theta: 0.0}}
  - {name: f13, leader: f12, offset: {l: 1.5, phi: pi}, initial: {x: -19.5, y: 0.0, theta: 0.0}}
  - {name: f14, leader: f13, offset: {l: 1.5, phi: pi}, initial: {x: -21.0, y: 0.0, theta: 0.0}}
  - {name: f15, leader: f14, offset: {l: 1.5, phi: pi}, initial: {x: -22.5, y: 0.0, theta: 0.0}}
  - {name: f16, leader: f15, offset: {l: 1.5, phi: pi}, initial: {x: -24.0, y: 0.0, theta: 0.0}}
  - {name: f17, leader: f16, offset: {l: 1.5, phi: pi}, initial: {x: -25.5, y: 0.0, theta: 0.0}}
  - {name: f18, leader: f17, offset: {l: 1.5, phi: pi}, initial: {x: -27.0, y: 0.0, theta: 0.0}}
  - {name: f19, leader: f18, offset: {l: 1.5, phi: pi}, initial: {x: -28.5, y: 0.0, theta: 0.0}}
