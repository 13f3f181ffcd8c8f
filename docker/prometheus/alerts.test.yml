# Unit tests of alerts.yml: `promtool test rules alerts.test.yml` (docker/check.sh runs it).
# Each test feeds series as the service exports them (one sample a second, like the scrape) and
# lists the alerts that must be firing at given times; `exp_alerts: []` means none may fire
# (pending ones are not listed). Series values: `a+bxn` is a, a+b, ... (n + 1 samples), `axn` is
# a repeated n + 1 times.
rule_files:
  - alerts.yml
evaluation_interval: 1s

tests:
  # Scrapes fail from t = 21 s: pending for 10 s, then firing.
  - name: service down
    interval: 1s
    input_series:
      - series: 'up{job="ratebench",instance="127.0.0.1:9187"}'
        values: '1x20 0x30'
    alert_rule_test:
      - {eval_time: 20s, alertname: RatebenchDown, exp_alerts: []}
      - {eval_time: 29s, alertname: RatebenchDown, exp_alerts: []}
      - eval_time: 32s
        alertname: RatebenchDown
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "127.0.0.1:9187"}
            exp_annotations:
              summary: "ratebench on 127.0.0.1:9187 cannot be scraped"
              description: "Prometheus has not scraped 127.0.0.1:9187 for 10 s, so none of ratebench's other alerts can fire. Check that the service runs (`ratebench run` exited?), that it listens on this address, and that the scrape token matches its --token-file (Status > Targets in Prometheus shows the scrape error)."

  # One quick stop (reason uncertainty) at t = 61 s; the other reasons stay at 0; a second service
  # restarts (its counter drops from 5 to 0), which is no quick stop.
  - name: quick stop
    interval: 1s
    input_series:
      - series: 'ratebench_quick_stops_total{job="ratebench",instance="a:9187",reason="uncertainty"}'
        values: '0x60 1x600'
      - series: 'ratebench_quick_stops_total{job="ratebench",instance="a:9187",reason="operator"}'
        values: '0x660'
      - series: 'ratebench_quick_stops_total{job="ratebench",instance="b:9187",reason="emcy"}'
        values: '5x30 0x630'
    alert_rule_test:
      - {eval_time: 60s, alertname: RatebenchQuickStop, exp_alerts: []}
      - eval_time: 62s
        alertname: RatebenchQuickStop
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "a:9187", reason: uncertainty}
            exp_annotations:
              summary: "ratebench on a:9187 commanded a quick stop: uncertainty"
              description: "The controller commanded the drive's quick stop (reason `uncertainty`, 1 in the last 5 min). The table decelerates at the drive's quick-stop ramp and the stop stays latched until an operator clears it. Find the cause before moving the table again: `curl -s a:9187/status` and the service's log. drive_fault / emcy: the drive's error code (0x603F) and its display; heartbeat_lost / drive_lost: the CAN link and the drive's power; drive_not_operational: the drive's heartbeat left NMT operational (a reset or an NMT command from another master); no_estimate: every channel stale (links, cables); uncertainty: the channels' uncertainties on the dashboard; trip_rate: the rate exceeded the trip limit (controller gains, the load); operator: someone sent POST /stop?quick=true."
      - eval_time: 5m
        alertname: RatebenchQuickStop
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "a:9187", reason: uncertainty}
            exp_annotations:
              summary: "ratebench on a:9187 commanded a quick stop: uncertainty"
              description: "The controller commanded the drive's quick stop (reason `uncertainty`, 1 in the last 5 min). The table decelerates at the drive's quick-stop ramp and the stop stays latched until an operator clears it. Find the cause before moving the table again: `curl -s a:9187/status` and the service's log. drive_fault / emcy: the drive's error code (0x603F) and its display; heartbeat_lost / drive_lost: the CAN link and the drive's power; drive_not_operational: the drive's heartbeat left NMT operational (a reset or an NMT command from another master); no_estimate: every channel stale (links, cables); uncertainty: the channels' uncertainties on the dashboard; trip_rate: the rate exceeded the trip limit (controller gains, the load); operator: someone sent POST /stop?quick=true."
      # 5 min after the quick stop it resolves.
      - {eval_time: 7m, alertname: RatebenchQuickStop, exp_alerts: []}

  # Today's drive states: the heartbeat stops at t = 21 s, its age grows from 2 s.
  - name: drive lost by its heartbeat age
    interval: 1s
    input_series:
      - series: 'ratebench_drive_state{job="ratebench",instance="a:9187",state="operation_enabled"}'
        values: '1x40'
      - series: 'ratebench_drive_state{job="ratebench",instance="a:9187",state="unknown"}'
        values: '0x40'
      - series: 'ratebench_drive_heartbeat_age_seconds{job="ratebench",instance="a:9187"}'
        values: '0.1x20 2+1x20'
    alert_rule_test:
      - {eval_time: 20s, alertname: RatebenchDriveLost, exp_alerts: []}
      - {eval_time: 22s, alertname: RatebenchDriveLost, exp_alerts: []}
      - eval_time: 25s
        alertname: RatebenchDriveLost
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "a:9187"}
            exp_annotations:
              summary: "ratebench on a:9187 has lost the drive"
              description: "For at least 3 s the service has not heard the drive (state `lost`, or no heartbeat for more than 1 s). Its commands, the quick stop among them, may not reach the drive: only the drive's own protection (consumer heartbeat, 0x6007) stops the table. Stay clear of the table, check the drive's power and the CAN link (cable, termination, adapter; `candump` on the bus), and confirm at the drive that it is disabled."

  # Issue 11's state `lost`, from t = 11 s, while the last heartbeat age the service reports is
  # still small; before it the series exists at 0. Instance b never heard its drive (1e9 s).
  - name: drive lost by the state lost, and a drive never heard
    interval: 1s
    input_series:
      - series: 'ratebench_drive_state{job="ratebench",instance="a:9187",state="lost"}'
        values: '0x10 1x20'
      - series: 'ratebench_drive_state{job="ratebench",instance="a:9187",state="operation_enabled"}'
        values: '1x10 0x20'
      - series: 'ratebench_drive_heartbeat_age_seconds{job="ratebench",instance="a:9187"}'
        values: '0.1x30'
      - series: 'ratebench_drive_state{job="ratebench",instance="b:9187",state="unknown"}'
        values: '1x30'
      - series: 'ratebench_drive_heartbeat_age_seconds{job="ratebench",instance="b:9187"}'
        values: '1e9x30'
    alert_rule_test:
      - {eval_time: 2s, alertname: RatebenchDriveLost, exp_alerts: []}
      - eval_time: 12s
        alertname: RatebenchDriveLost
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "b:9187"}
            exp_annotations:
              summary: "ratebench on b:9187 has lost the drive"
              description: "For at least 3 s the service has not heard the drive (state `lost`, or no heartbeat for more than 1 s). Its commands, the quick stop among them, may not reach the drive: only the drive's own protection (consumer heartbeat, 0x6007) stops the table. Stay clear of the table, check the drive's power and the CAN link (cable, termination, adapter; `candump` on the bus), and confirm at the drive that it is disabled."
      - eval_time: 15s
        alertname: RatebenchDriveLost
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "a:9187"}
            exp_annotations:
              summary: "ratebench on a:9187 has lost the drive"
              description: "For at least 3 s the service has not heard the drive (state `lost`, or no heartbeat for more than 1 s). Its commands, the quick stop among them, may not reach the drive: only the drive's own protection (consumer heartbeat, 0x6007) stops the table. Stay clear of the table, check the drive's power and the CAN link (cable, termination, adapter; `candump` on the bus), and confirm at the drive that it is disabled."
          - exp_labels: {severity: critical, job: ratebench, instance: "b:9187"}
            exp_annotations:
              summary: "ratebench on b:9187 has lost the drive"
              description: "For at least 3 s the service has not heard the drive (state `lost`, or no heartbeat for more than 1 s). Its commands, the quick stop among them, may not reach the drive: only the drive's own protection (consumer heartbeat, 0x6007) stops the table. Stay clear of the table, check the drive's power and the CAN link (cable, termination, adapter; `candump` on the bus), and confirm at the drive that it is disabled."

  # Fault reaction at t = 10 s, fault from 11 s: one episode, firing 2 s after it began.
  - name: drive fault
    interval: 1s
    input_series:
      - series: 'ratebench_drive_state{job="ratebench",instance="a:9187",state="operation_enabled"}'
        values: '1x9 0x20'
      - series: 'ratebench_drive_state{job="ratebench",instance="a:9187",state="fault_reaction_active"}'
        values: '0x9 1 0x19'
      - series: 'ratebench_drive_state{job="ratebench",instance="a:9187",state="fault"}'
        values: '0x10 1x19'
    alert_rule_test:
      - {eval_time: 11s, alertname: RatebenchDriveFault, exp_alerts: []}
      - eval_time: 13s
        alertname: RatebenchDriveFault
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "a:9187"}
            exp_annotations:
              summary: "the drive of ratebench on a:9187 is in fault"
              description: "The drive's statusword has said fault (or fault reaction active) for 2 s: it produces no torque and the table coasts or is braked by the drive. Read the error code (0x603F; the EMCY in the service's log, `/status`), remove the cause at the drive, then clear the fault and the latched quick stop before a new profile."

  # gyro: stale from 11 s, rejected from 21 s (one episode out of the fusion: fires at 41 s);
  # encoder: stale for 21 s only, then ok: never fires.
  - name: channel out of the fusion
    interval: 1s
    input_series:
      - series: 'ratebench_channel_state{job="ratebench",instance="a:9187",channel="gyro",state="ok"}'
        values: '1x10 0x40'
      - series: 'ratebench_channel_state{job="ratebench",instance="a:9187",channel="gyro",state="stale"}'
        values: '0x10 1x10 0x30'
      - series: 'ratebench_channel_state{job="ratebench",instance="a:9187",channel="gyro",state="rejected"}'
        values: '0x20 1x30'
      - series: 'ratebench_channel_state{job="ratebench",instance="a:9187",channel="encoder",state="ok"}'
        values: '1x10 0x20 1x20'
      - series: 'ratebench_channel_state{job="ratebench",instance="a:9187",channel="encoder",state="stale"}'
        values: '0x10 1x20 0x20'
      - series: 'ratebench_channel_state{job="ratebench",instance="a:9187",channel="encoder",state="rejected"}'
        values: '0x50'
    alert_rule_test:
      - {eval_time: 39s, alertname: RatebenchChannelOutOfFusion, exp_alerts: []}
      - eval_time: 42s
        alertname: RatebenchChannelOutOfFusion
        exp_alerts:
          - exp_labels: {severity: warning, job: ratebench, instance: "a:9187", channel: gyro}
            exp_annotations:
              summary: "ratebench channel gyro on a:9187 out of the fusion for 30 s"
              description: "The gyro channel has been stale (no sample within its timeout) or rejected by the estimator for 30 s: the fused rate comes from the other channels, and its uncertainty may be larger. `curl -s a:9187/status` gives the channel's state and the estimator's reason. Stale: its link (frames per link, link errors and reconnects on the dashboard), the sensor's power and cable. Rejected: the sensor disagrees with the others (calibration, mounting, a fault of the sensor)."

  # tangential drops out 6 times in the first 6 s (stale and estimator episodes summed), then
  # holds; centripetal 3 times: only tangential fires, and it resolves 5 min later.
  - name: channel flapping
    interval: 1s
    input_series:
      - series: 'ratebench_channel_rejections_total{job="ratebench",instance="a:9187",channel="tangential",reason="stale"}'
        values: '0+1x4 4x400'
      - series: 'ratebench_channel_rejections_total{job="ratebench",instance="a:9187",channel="tangential",reason="estimator"}'
        values: '0x4 1 2x400'
      - series: 'ratebench_channel_rejections_total{job="ratebench",instance="a:9187",channel="centripetal",reason="stale"}'
        values: '0+1x3 3x400'
    alert_rule_test:
      - eval_time: 60s
        alertname: RatebenchChannelFlapping
        exp_alerts:
          - exp_labels: {severity: warning, job: ratebench, instance: "a:9187", channel: tangential}
            exp_annotations:
              summary: "ratebench channel tangential on a:9187 keeps dropping out of the fusion"
              description: "The tangential channel went out of the fusion (stale or rejected) 6 times in 5 min. Look at the rejections by reason and the link errors on the dashboard: a loose cable or an overloaded link (stale), or a sensor near the edge of its consistency (estimator)."
      - {eval_time: 6m, alertname: RatebenchChannelFlapping, exp_alerts: []}

  # Under the bound, over it from 11 s (fires at 16 s), under it again from 22 s, NaN from 33 s.
  - name: uncertainty over its bound
    interval: 1s
    input_series:
      - series: 'ratebench_rate_uncertainty_radians_per_second{job="ratebench",instance="a:9187"}'
        values: '0.005x10 0.02x10 0.001x10 NaN NaN NaN NaN NaN NaN NaN NaN NaN NaN NaN'
    alert_rule_test:
      - {eval_time: 15s, alertname: RatebenchUncertaintyOverBound, exp_alerts: []}
      - eval_time: 18s
        alertname: RatebenchUncertaintyOverBound
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "a:9187"}
            exp_annotations:
              summary: "ratebench on a:9187: fused rate uncertainty 0.02 rad/s over its bound"
              description: "For 5 s the standard uncertainty of the fused rate has been above 0.01 rad/s (service.control.max_uncertainty_rad_s), or not a number: the rate cannot be trusted for control or for a test, and the controller quick-stops on it. See which channels are in the fusion and their uncertainties on the dashboard: the precise ones (gyro, encoder) stale or rejected leave only coarse ones."
      - {eval_time: 30s, alertname: RatebenchUncertaintyOverBound, exp_alerts: []}
      - {eval_time: 36s, alertname: RatebenchUncertaintyOverBound, exp_alerts: []}
      - eval_time: 40s
        alertname: RatebenchUncertaintyOverBound
        exp_alerts:
          - exp_labels: {severity: critical, job: ratebench, instance: "a:9187"}
            exp_annotations:
              summary: "ratebench on a:9187: fused rate uncertainty NaN rad/s over its bound"
              description: "For 5 s the standard uncertainty of the fused rate has been above 0.01 rad/s (service.control.max_uncertainty_rad_s), or not a number: the rate cannot be trusted for control or for a test, and the controller quick-stops on it. See which channels are in the fusion and their uncertainties on the dashboard: the precise ones (gyro, encoder) stale or rejected leave only coarse ones."

  # 1000 cycles a second; a misses 5 a second (0.5 %), b 20 a second (2 %): only b fires, after
  # its minute pending.
  - name: deadline misses
    interval: 1s
    input_series:
      - series: 'ratebench_control_loop_period_seconds_count{job="ratebench",instance="a:9187"}'
        values: '0+1000x200'
      - series: 'ratebench_control_deadline_misses_total{job="ratebench",instance="a:9187"}'
        values: '0+5x200'
      - series: 'ratebench_control_loop_period_seconds_count{job="ratebench",instance="b:9187"}'
        values: '0+1000x200'
      - series: 'ratebench_control_deadline_misses_total{job="ratebench",instance="b:9187"}'
        values: '0+20x200'
    alert_rule_test:
      - {eval_time: 55s, alertname: RatebenchDeadlineMisses, exp_alerts: []}
      - eval_time: 70s
        alertname: RatebenchDeadlineMisses
        exp_alerts:
          - exp_labels: {severity: warning, job: ratebench, instance: "b:9187"}
            exp_annotations:
              summary: "ratebench on b:9187 misses 2% of its control deadlines"
              description: "More than 1 % of control cycles over the last minute started more than one period late, for a minute: the commands reach the drive irregularly and the rate control degrades. Look for load on the machine (other processes, swapping, a debug build), the loop period quantiles on the dashboard, and run the control thread at a real-time priority (SCHED_FIFO)."
