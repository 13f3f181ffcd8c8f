//! candump log files: read and write.
