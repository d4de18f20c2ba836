# Three ArduPilot Rover SITL instances as one fleet: `leader` drives a gentle S-curve,
# f1 follows it and f2 follows f1 (a chain), each 3 m behind and to the right of the
# robot it follows (an echelon).  Change `backend: mavlink` below to `sim` (or run
# `fleet sim`) for the same scenario on simulated unicycles.
#
# The rovers' homes must be where `initial` says (ENU metres about mavlink.origin, which
# is ArduPilot's default SITL location CMAC); start SITL with those homes (docs/sitl.md):
#
#   sim_vehicle.py -v Rover -f rover-skid -I0 --sysid 1 --no-mavproxy -w --use-dir=rover0 -l -35.36326200,149.16523700,584,90   # leader (0, 0)
#   sim_vehicle.py -v Rover -f rover-skid -I1 --sysid 2 --no-mavproxy -w --use-dir=rover1 -l -35.36328112,149.16521366,584,90   # f1 (-2.1213, -2.1213)
#   sim_vehicle.py -v Rover -f rover-skid -I2 --sysid 3 --no-mavproxy -w --use-dir=rover2 -l -35.36330024,149.16519032,584,90   # f2 (-4.2426, -4.2426)
#
# Those `initial` poses are the followers' slots at t = 0 (offset l = 3 m, phi = 5*pi/4 in the frame of the
# robot followed, all facing east): the run starts in formation (tests/test_gcs_failsafe.py checks the homes
# here, in docs/sitl.md and in docker-compose.yml against fleet.geo and the offsets, within 0.05 m).
#
# (start -I0 first: sim_vehicle.py's instance 0 kills every SITL already running.)
#
# (-l LAT,LON,ALT,HEADING: heading 90 deg clockwise from north = facing east = theta 0.)
# Instance N listens on TCP 5760 + 10 N.  Under docker compose the bridges get
# `--url tcp:sitlN:5760` instead (docker-compose.yml).
#
# Limits are those of SITL's rover-skid: WP_SPEED 3 m/s (its .parm file,
# Tools/autotest/default_params/rover-skid.parm, sets CRUISE_SPEED 3, which Rover reads as WP_SPEED;
# read on Rover 4.7.0-dev SITL, issue 14), ATC_STR_RAT_MAX 120 deg/s and ATC_ACCEL_MAX 1 m/s^2
# (AR_AttitudeControl.cpp defaults; 360 deg/s in older releases).  The law is held below the first two
# (v_max 1.5 m/s, w_max 1 rad/s) and its acceleration at the third (a_max 1 m/s^2), because the rover
# does not change speed at once.  Check with `param show WP_SPEED ATC_*` in MAVProxy.
#
# configure_failsafe: true lets each bridge set its rover's GCS failsafe at start (SYSID_MYGCS = 245,
# FS_GCS_ENABLE 1, FS_ACTION 2 Hold, FS_GCS_TIMEOUT 2 s), so a rover whose bridge dies goes to HOLD by itself
# (docs/sitl.md, "A rover whose bridge dies").  It writes the autopilot's parameters: here SITL's, which -w
# wipes at every start.  Set it to false before pointing this file at a vehicle whose parameters you keep.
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
  wp_speed: 3.0        # WP_SPEED [m/s] of SITL's rover-skid (Rover's own default is 2)
  turn_rate_max: 120.0 # ATC_STR_RAT_MAX [deg/s]
  configure_failsafe: true    # the bridges set the GCS failsafe (see above: changes the rovers' parameters)
  gcs_failsafe_timeout: 2.0   # FS_GCS_TIMEOUT [s]; HOLD FS_GCS_TIMEOUT + FS_TIMEOUT (1.5) after a bridge dies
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
    initial: {x: -2.1213, y: -2.1213, theta: 0.0}   # its slot behind the leader
    mavlink: {url: "tcp:127.0.0.1:5770"}
  - name: f2
    leader: f1
    offset: {l: 3.0, phi: 5*pi/4}
    initial: {x: -4.2426, y: -4.2426, theta: 0.0}   # its slot behind f1
    mavlink: {url: "tcp:127.0.0.1:5780"}
