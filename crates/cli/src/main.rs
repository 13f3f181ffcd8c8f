//! `ratebench`: the command line of the rate-table software.

fn main() {}
