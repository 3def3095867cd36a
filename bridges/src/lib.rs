//! Real-I/O bridges (in progress).
