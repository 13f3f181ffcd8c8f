//! Physical simulation of a rate table and its sensors.
