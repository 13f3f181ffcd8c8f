//! Whole-system tests of ratebench live in `tests/tests/`; this library holds their shared helpers.
