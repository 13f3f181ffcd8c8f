//! Shared types of ratebench: channels, the samples CSV format and the bench configuration.
