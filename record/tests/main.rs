//! Integration tests of recordings and the live view.
//!
//! One test binary for the crate (one link instead of one per file); each
//! module is one area, sharing the helpers in `common`.

mod layout;
mod live;
mod mcap;
