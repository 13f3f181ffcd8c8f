//! Angles on the circle.

use std::f64::consts::{PI, TAU};

/// `x` (rad) wrapped to `(−π, π]`: the shortest way round from one reading of a wrapping angle
/// to the next, `next = prev + wrap_pi(raw_next − raw_prev)`, which unwraps a reading that moves
/// less than half a turn between samples.
pub fn wrap_pi(x: f64) -> f64 {
    let y = x - TAU * (x / TAU).round();
    if y <= -PI { y + TAU } else { y }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_pi_is_in_range() {
        for x in [-10.0, -PI, -3.0, 0.0, 3.0, PI, 7.0, 100.0] {
            let y = wrap_pi(x);
            assert!(y > -PI && y <= PI, "{x} -> {y}");
            assert!(((x - y) / TAU - ((x - y) / TAU).round()).abs() < 1e-9);
        }
        assert_eq!(wrap_pi(-PI), PI);
    }
}
