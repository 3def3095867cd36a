//! Plots of a trace (in progress).
