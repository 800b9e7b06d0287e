//! End-to-end tests across the AeroDPO crates live in `tests/tests/`.
