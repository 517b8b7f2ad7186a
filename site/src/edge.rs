//! Per-box pipeline settings (sources, detector model and class map, heat-spot thresholds).
