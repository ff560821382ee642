//! raed-client: the library every part of raed links.
//!
//! - [`schema`]: named, typed step fields and their compatibility.
//! - [`archive`]: the on-disk experiment archive (writer, reader, verify).
//! - [`steps`]: columnar runs of steps that writers append.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod archive;
pub mod schema;
pub mod steps;
