# bench_driver (dfls_ros/drivers/bench_driver.py): ROS 2 lifecycle driver between the bench wire
# protocol (UDP, docs/bench_protocol.md) and the bench interface contract (bench_interface.yaml).
# Use: bench_driver --ros-args --params-file config/bench_driver.yaml
# Every value is checked at start (clear error, exit code 2); unknown keys are an error too.
bench_driver:
  ros__parameters:
    device_host: 127.0.0.1      # IPv4 address of the bench device (bench_device --bind)
    device_port: 47810          # its UDP port (bench_device --port)
    local_host: 127.0.0.1       # address this driver binds (bench_device --peer HOST:PORT)
    local_port: 47811           # UDP port for telemetry/ACK/DIAG (0: any free port)
    telemetry_timeout: 0.25     # s, steady clock: no TELEMETRY frame this long -> ERROR (5 periods at 20 Hz)
    request_timeout: 0.3        # s, wait for the ACK of an arm/disarm/estop/clear request, per attempt
    request_retries: 2          # extra attempts when no ACK arrives
    diagnostics_period: 1.0     # s, /diagnostics publication period (steady clock)
    autostart: true             # configure + activate at start (false: wait for a lifecycle manager)
    key_file: ""                # link key file ('<id> <hex>' lines, mode 0600, docs/bench_protocol.md); "" = none:
                                #   arming and set-points refused (dfls-bench --bench device makes one per run)
    insecure_loopback: false    # without key_file: arm and forward anyway (loopback addresses only)
    handshake_interval: 1.0     # s: new session handshake after this long without a valid frame (and retry period)
    setpoint_copies: 3          # SETPOINT frames sent per command, separate datagrams (1..4): on a lossy link a
                                #   command is lost only if every copy is (10 % loss: 0.1 % with 3, 1 % with 2);
                                #   a lost command holds the last set-point a whole period (docs/bench_protocol.md)
    max_frame_loss: 0.4         # share of the device's frames lost over frame_loss_window above which the link is
                                #   degraded: the bench is disarmed and arming refused until the loss is back
                                #   under 3/4 of it a window later; an outage is the telemetry timeout (link_quality.py)
    frame_loss_window: 2.0      # s, that window (0.5..60)
    stamp_source: device        # telemetry stamped with its sample instant (the frame's device clock through a
                                #   minimum-delay filter, drivers/sample_clock.py) or "arrival" (link jitter in the stamp)
