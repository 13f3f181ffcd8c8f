//! The ratebench service: links, estimator, control loop, drive commands, metrics, safety.
