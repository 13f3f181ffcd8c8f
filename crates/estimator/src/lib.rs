//! Rate estimation for rotary test tables: error laws, per-channel maximum likelihood, fusion, Kalman filter, calibration.
