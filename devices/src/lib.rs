//! Virtual devices of a rate-table bench (KVH IMU on a pty, CANopen nodes) and device profiles.
