//! The multi-process real-time stack: stage processes, real-time set-up,
//! histograms, signals and the launcher.

pub mod alloc;
pub mod bridge_io;
pub mod hist;
pub mod launch;
pub mod rt;
pub mod signals;
pub mod stages;
