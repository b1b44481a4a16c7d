//! ROSMASTER X3 expansion board.
