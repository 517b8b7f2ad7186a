//! Charts of a [`crate::report::Report`]: per-period bars, the cumulative line and the design
//! baseline (S0 Fig. 11), as hand-written SVG or as a PNG drawn pixel by pixel.
