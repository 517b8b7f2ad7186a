//! The simulator as a library: scenarios, ground truth, rendering, virtual boxes, scoring.
