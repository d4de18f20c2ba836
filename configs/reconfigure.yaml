# A leader and four followers that change formation twice while they drive (docs/chains.md,
# "Changing the formation while it runs"): a line (each 1.2 m behind the robot before it) until
# t = 30 s, then a wedge (f1 and f2 on either side behind the leader, f3 behind f1, f4 behind f2:
# new leaders for f2 and f4), then the line again at t = 60 s.  Every follower approaches its new
# slot over a transition timed so that the slot's extra speed stays within 20 % of v_max; no jump.
#
# Law: virtual_tracking (it holds its slots closely, so the changes show in the metrics);
# limits of a Pioneer 3-DX-class robot; the safety filter on (the default).  `fleet report` on the
# recording prints the metrics per segment between the changes.
name: reconfigure
step: 0.01
duration: 90.0
control:
  law: virtual_tracking
  limits: {v_max: 1.2, w_max: 5.0}
formation: {reference: root}   # every slot placed on the root's pose through the composed offsets (docs/chains.md)
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    motion:
      kind: segments
      segments:
        - {duration: 35.0, v: 0.3, w: 0.0}     # straight east
        - {duration: 20.0, v: 0.3, w: 0.04}    # a gentle left arc (46 degrees)
        - {duration: 35.0, v: 0.3, w: 0.0}     # straight
  - name: f1
    leader: leader
    offset: {l: 1.2, phi: pi}
    initial_relative: {lx: -1.2, ly: 0.0}
  - name: f2
    leader: f1
    offset: {l: 1.2, phi: pi}
    initial_relative: {lx: -1.2, ly: 0.0}
  - name: f3
    leader: f2
    offset: {l: 1.2, phi: pi}
    initial_relative: {lx: -1.2, ly: 0.0}
  - name: f4
    leader: f3
    offset: {l: 1.2, phi: pi}
    initial_relative: {lx: -1.2, ly: 0.0}
changes:
  - at: 30.0   # line -> wedge
    robots:
      f1: {offset: {l: 1.5, phi: 5*pi/4}}
      f2: {leader: leader, offset: {l: 1.5, phi: 3*pi/4}}
      f3: {leader: f1, offset: {l: 1.5, phi: 5*pi/4}}
      f4: {leader: f2, offset: {l: 1.5, phi: 3*pi/4}}
  - at: 60.0   # wedge -> line
    robots:
      f1: {offset: {l: 1.2, phi: pi}}
      f2: {leader: f1, offset: {l: 1.2, phi: pi}}
      f3: {leader: f2, offset: {l: 1.2, phi: pi}}
      f4: {leader: f3, offset: {l: 1.2, phi: pi}}
