# Alert rules for ratebench, loaded by prometheus.yml (rule_files). Unit tests with input series
# and the alerts expected from them: alerts.test.yml (`promtool test rules alerts.test.yml`, run by
# docker/check.sh). Names of metrics and labels: crates/service/src/metrics.rs.
#
# Every alert keeps the labels `job` and `instance` (one alert per ratebench service), and where it
# concerns one part of the bench, that part's label (`reason`, `channel`).
#
# Two thresholds copy the service's settings and must be kept equal to them when those change:
#   - RatebenchUncertaintyOverBound: service.control.max_uncertainty_rad_s (default 0.01 rad/s);
#   - RatebenchDriveLost: twice service.heartbeat_timeout_s (default 0.5 s).
groups:
  - name: ratebench
    rules:
      - alert: RatebenchDown
        # Without a scrape no other alert of this file can fire: this one says so.
        expr: up{job="ratebench"} == 0
        for: 10s
        labels:
          severity: critical
        annotations:
          summary: "ratebench on {{ $labels.instance }} cannot be scraped"
          description: >-
            Prometheus has not scraped {{ $labels.instance }} for 10 s, so none of ratebench's
            other alerts can fire. Check that the service runs (`ratebench run` exited?), that it
            listens on this address, and that the scrape token matches its --token-file
            (Status > Targets in Prometheus shows the scrape error).

      - alert: RatebenchQuickStop
        # The counter of every reason exists from the start at 0, so the first quick stop is an
        # increase; the alert holds for 5 min after the last one.
        expr: increase(ratebench_quick_stops_total[5m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "ratebench on {{ $labels.instance }} commanded a quick stop: {{ $labels.reason }}"
          description: >-
            The controller commanded the drive's quick stop (reason `{{ $labels.reason }}`,
            {{ $value | printf "%.0f" }} in the last 5 min). The table decelerates at the drive's
            quick-stop ramp and the stop stays latched until an operator clears it. Find the cause
            before moving the table again: `curl -s {{ $labels.instance }}/status` and the
            service's log. drive_fault / emcy: the drive's error code (0x603F) and its display;
            heartbeat_lost / drive_lost: the CAN link and the drive's power;
            drive_not_operational: the drive's heartbeat left NMT operational (a reset or an NMT
            command from another master); no_estimate: every
            channel stale (links, cables); uncertainty: the channels' uncertainties on the
            dashboard; trip_rate: the rate exceeded the trip limit (controller gains, the load);
            operator: someone sent POST /stop?quick=true.

      - alert: RatebenchDriveLost
        # `state="lost"`: the service's own verdict that no TPDO or heartbeat came from the drive
        # within its configured time (issue 11; the label value does not exist before that). Until
        # then, and as a second opinion after, the heartbeat age: twice the heartbeat timeout. A
        # drive never heard reports an age of 1e9 s, so this also fires when the drive never came
        # up (and on a bench without a drive: delete or silence the alert there).
        expr: >-
          max by (job, instance) (ratebench_drive_state{state="lost"}) == 1
          or
          max by (job, instance) (ratebench_drive_heartbeat_age_seconds) > 1
        for: 3s
        labels:
          severity: critical
        annotations:
          summary: "ratebench on {{ $labels.instance }} has lost the drive"
          description: >-
            For at least 3 s the service has not heard the drive (state `lost`, or no heartbeat
            for more than 1 s). Its commands, the quick stop among them, may not reach the drive:
            only the drive's own protection (consumer heartbeat, 0x6007) stops the table. Stay
            clear of the table, check the drive's power and the CAN link (cable, termination,
            adapter; `candump` on the bus), and confirm at the drive that it is disabled.

      - alert: RatebenchDriveFault
        expr: max by (job, instance) (ratebench_drive_state{state=~"fault|fault_reaction_active"}) == 1
        for: 2s
        labels:
          severity: critical
        annotations:
          summary: "the drive of ratebench on {{ $labels.instance }} is in fault"
          description: >-
            The drive's statusword has said fault (or fault reaction active) for 2 s: it produces
            no torque and the table coasts or is braked by the drive. Read the error code
            (0x603F; the EMCY in the service's log, `/status`), remove the cause at the drive,
            then clear the fault and the latched quick stop before a new profile.

      - alert: RatebenchChannelOutOfFusion
        # Both states together, so that a channel going from stale to rejected does not restart
        # the wait.
        expr: max by (job, instance, channel) (ratebench_channel_state{state=~"stale|rejected"}) == 1
        for: 30s
        labels:
          severity: warning
        annotations:
          summary: "ratebench channel {{ $labels.channel }} on {{ $labels.instance }} out of the fusion for 30 s"
          description: >-
            The {{ $labels.channel }} channel has been stale (no sample within its timeout) or
            rejected by the estimator for 30 s: the fused rate comes from the other channels, and
            its uncertainty may be larger. `curl -s {{ $labels.instance }}/status` gives the
            channel's state and the estimator's reason. Stale: its link (frames per link, link
            errors and reconnects on the dashboard), the sensor's power and cable. Rejected: the
            sensor disagrees with the others (calibration, mounting, a fault of the sensor).

      - alert: RatebenchChannelFlapping
        # A channel that keeps dropping out for less than the 30 s above.
        expr: sum by (job, instance, channel) (increase(ratebench_channel_rejections_total[5m])) > 5
        labels:
          severity: warning
        annotations:
          summary: "ratebench channel {{ $labels.channel }} on {{ $labels.instance }} keeps dropping out of the fusion"
          description: >-
            The {{ $labels.channel }} channel went out of the fusion (stale or rejected)
            {{ $value | printf "%.0f" }} times in 5 min. Look at the rejections by reason and the
            link errors on the dashboard: a loose cable or an overloaded link (stale), or a sensor
            near the edge of its consistency (estimator).

      - alert: RatebenchUncertaintyOverBound
        # 0.01 rad/s: service.control.max_uncertainty_rad_s; keep equal. A NaN (x != x) is over
        # any bound, as the service's supervisor treats it.
        expr: >-
          ratebench_rate_uncertainty_radians_per_second > 0.01
          or
          ratebench_rate_uncertainty_radians_per_second != ratebench_rate_uncertainty_radians_per_second
        for: 5s
        labels:
          severity: critical
        annotations:
          summary: 'ratebench on {{ $labels.instance }}: fused rate uncertainty {{ $value | printf "%.3g" }} rad/s over its bound'
          description: >-
            For 5 s the standard uncertainty of the fused rate has been above 0.01 rad/s
            (service.control.max_uncertainty_rad_s), or not a number: the rate cannot be trusted
            for control or for a test, and the controller quick-stops on it. See which channels
            are in the fusion and their uncertainties on the dashboard: the precise ones (gyro,
            encoder) stale or rejected leave only coarse ones.

      - alert: RatebenchDeadlineMisses
        # A share of control cycles, whatever the loop rate.
        expr: >-
          rate(ratebench_control_deadline_misses_total[1m])
            / rate(ratebench_control_loop_period_seconds_count[1m])
          > 0.01
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "ratebench on {{ $labels.instance }} misses {{ $value | humanizePercentage }} of its control deadlines"
          description: >-
            More than 1 % of control cycles over the last minute started more than one period late,
            for a minute: the commands reach the drive irregularly and the rate control degrades.
            Look for load on the machine (other processes, swapping, a debug build), the loop
            period quantiles on the dashboard, and run the control thread at a real-time priority
            (SCHED_FIFO).
