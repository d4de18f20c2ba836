# Three ArduPilot Rover SITL instances as one fleet: `leader` drives a gentle S-curve,
# f1 follows it and f2 follows f1 (a chain), each 3 m behind and to the right of the
# robot it follows (an echelon).  Change `backend: mavlink` below to `sim` (or run
# `fleet sim`) for the same scenario on simulated unicycles.
#
# The rovers' homes must be where `initial` says (ENU metres about mavlink.origin, which
# is ArduPilot's default SITL location CMAC); start SITL with those homes (docs/sitl.md):
#
#   sim_vehicle.py -v Rover -f rover-skid -I0 --sysid 1 --no-mavproxy -w --use-dir=rover0 -l -35.3632620,149.1652370,584,90   # leader  (0, 0)
#   sim_vehicle.py -v Rover -f rover-skid -I1 --sysid 2 --no-mavproxy -w --use-dir=rover1 -l -35.3632710,149.1652040,584,90   # f1   (-3, -1)
#   sim_vehicle.py -v Rover -f rover-skid -I2 --sysid 3 --no-mavproxy -w --use-dir=rover2 -l -35.3632935,149.1651820,584,90   # f2 (-5, -3.5)
#
# (start -I0 first: sim_vehicle.py's instance 0 kills every SITL already running.)
#
# (-l LAT,LON,ALT,HEADING: heading 90 deg clockwise from north = facing east = theta 0.)
# Instance N listens on TCP 5760 + 10 N.  Under docker compose the bridges get
# `--url tcp:sitlN:5760` instead (docker-compose.yml).
#
# Limits match ArduPilot Rover's defaults (AR_WPNav, AR_AttitudeControl.cpp): WP_SPEED
# 2 m/s, ATC_STR_RAT_MAX 120 deg/s (360 in older releases), ATC_ACCEL_MAX 1 m/s^2.  The law
# is held below the first two (v_max 1.5 m/s, w_max 1 rad/s) and its acceleration at the
# third (a_max 1 m/s^2), because the rover does not change speed at once.  A SITL frame's
# .parm file may override them: check with `param show WP_SPEED ATC_*` in MAVProxy.
name: sitl_rovers3
step: 0.01
duration: 120.0
backend: mavlink
# Controllers at the rovers' telemetry rate: the bridges publish a pose per telemetry cycle
# (stream_rate_hz, 25 Hz), and a follower ticks on each leader pose (with a timer two
# control periods after the last tick), so a 50 Hz control rate would only add ticks.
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
  wp_speed: 2.0        # WP_SPEED [m/s]
  turn_rate_max: 120.0 # ATC_STR_RAT_MAX [deg/s]
# Law: virtual_tracking (Kanayama on the slot) converges to the slot here; the paper's law
# (li_xiao, constant beta) leaves a steady lateral offset of about 1 m in this echelon
# (`fleet sim` shows both; docs/laws.md explains why).
#
# rover-skid's response, identified from a SITL recording of this file (`fleet identify`, docs/sitl.md "A model
# of the rover's response"): fleet sim and emulated rovers apply it, and each follower feeds its law its own
# pose predicted over it (control.lag_compensation, on by default with dynamics:).
dynamics: {tau_v: 0.16, tau_w: 0.0, dead_time: 0.04, a_max: 1.0, alpha_max: 2.0}
control:
  law: virtual_tracking
  # Gains for the rover's response: ky = 4, kth = 3.6 put Kanayama's lateral error dynamics at a natural
  # frequency v sqrt(ky) = 1.0-1.4 rad/s at the slots' 0.5-0.7 m/s, damping kth / (2 sqrt(ky)) = 0.9, below
  # 1 / (tau + dead_time) = 5 rad/s; alpha_max holds the turn command to the rover's 2 rad/s^2 (ATC_STR_ACC_MAX).
  virtual_tracking: {kx: 2.0, ky: 4.0, kth: 3.6}
  limits: {v_max: 1.5, w_max: 1.0, a_max: 1.0, alpha_max: 2.0}
robots:
  - name: leader
    initial: {x: 0.0, y: 0.0, theta: 0.0}
    mavlink: {url: "tcp:127.0.0.1:5760"}
    motion:
      kind: segments
      segments:
        - {duration: 15.0, v: 0.5, w: 0.0}     # straight east
        - {duration: 20.0, v: 0.5, w: 0.08}    # left arc, 92 degrees
        - {duration: 15.0, v: 0.5, w: 0.0}     # straight north
        - {duration: 20.0, v: 0.5, w: -0.08}   # right arc back to east
        - {duration: 50.0, v: 0.5, w: 0.0}     # straight east
  - name: f1
    leader: leader
    offset: {l: 3.0, phi: 5*pi/4}
    initial: {x: -3.0, y: -1.0, theta: 0.0}
    mavlink: {url: "tcp:127.0.0.1:5770"}
  - name: f2
    leader: f1
    offset: {l: 3.0, phi: 5*pi/4}
    initial: {x: -5.0, y: -3.5, theta: 0.0}
    mavlink: {url: "tcp:127.0.0.1:5780"}
