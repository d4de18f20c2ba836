# configs/sitl_circle2ms.yaml at half the speed: the leader drives 5 s straight east, two laps of a 5 m-radius
# circle at 1 m/s (w = 0.2 rad/s, left), then 20 s straight; f1 holds a slot 2 m directly behind it (slot
# speed on the circle 0.2 * sqrt(5^2 + 2^2) = 1.08 m/s).  On ArduPilot Rover SITL (rover-skid) `virtual_tracking`
# held this slot to 0.008 m on average (issue 14); this file carries the rover's identified response
# (`dynamics:`, docs/sitl.md "A model of the rover's response") and gains chosen for it.
#
#   fleet sim configs/sitl_circle1ms.yaml --out runs/circle1ms        # with the model and its compensation
#   python bench/sitl_model.py                                          # with and without, side by side
#
# Start SITL as for sitl_rovers3 (docs/sitl.md) with two instances: the leader at (0, 0) and f1 at (-2, 0):
#   sim_vehicle.py -v Rover -f rover-skid -I0 --sysid 1 --no-mavproxy -w --use-dir=rover0 -l -35.3632620,149.1652370,584,90
#   sim_vehicle.py -v Rover -f rover-skid -I1 --sysid 2 --no-mavproxy -w --use-dir=rover1 -l -35.3632620,149.1652150,584,90
name: sitl_circle1ms
step: 0.04           # s: the rovers' control rate (25 Hz), as in fleet up
duration: 88.0
backend: mavlink
fleet:
  control_rate_hz: 25.0
  robot_rate_hz: 25.0
mavlink:
  origin: {lat: -35.363262, lon: 149.165237, alt: 584.0}
  source_system: 245
  connect_timeout: 60.0
  arm_timeout: 90.0
  stream_rate_hz: 25.0
  send_rate_hz: 20.0
  wp_speed: 3.0        # WP_SPEED of rover-skid [m/s]
  turn_rate_max: 120.0 # ATC_STR_RAT_MAX [deg/s]
# Safety filter OFF, on purpose, and only here: a slot 2 m behind a leader at 2 m/s is closer than a rover that
# brakes at 1 m/s^2 (ATC_ACCEL_MAX) can stop in (v^2 / 2a = 2 m, plus its dead time and lag), so the filter
# (docs/safety.md, S1: the leader might stop at once) holds the follower to ~1.5 m/s and it falls ~1 m behind;
# the leader's filter brakes it too.  This file measures tracking at speed, as issue 14's SITL run did.
safety: {enabled: false}
# rover-skid's response, identified from the SITL recording (fleet identify, docs/sitl.md)
dynamics: {tau_v: 0.16, tau_w: 0.0, dead_time: 0.04, a_max: 1.0, alpha_max: 2.0}
control:
  law: virtual_tracking
  # Gains for the rover's response (docs/sitl.md), as in sitl_circle2ms.yaml: at v_r = 1.08 m/s, ky = 2 and
  # kth = 2.6 put the natural frequency v_r sqrt(ky) at 1.5 rad/s and the damping kth / (2 sqrt(ky)) at 0.92.
  virtual_tracking: {kx: 1.0, ky: 2.0, kth: 2.6}
  limits: {v_max: 3.0, w_max: 1.0, a_max: 1.0, alpha_max: 2.0}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    mavlink: {url: "tcp:127.0.0.1:5760"}
    motion:
      kind: segments
      segments:
        - {duration: 5.0, v: 1.0, w: 0.0}
        - {duration: 62.8319, v: 1.0, w: 0.2}   # two laps of a 5 m radius
        - {duration: 20.2, v: 1.0, w: 0.0}
  - name: f1
    leader: leader
    offset: {l: 2.0, phi: pi}
    initial: {x: -2.0, y: 0.0, theta: 0.0}
    mavlink: {url: "tcp:127.0.0.1:5770"}
