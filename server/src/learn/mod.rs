//! The learning domain: confidence scoring of demonstrations, and (on libtorch through tch)
//! the SAC actor, the Q critic and the four learners of the paper. No tonic or sqlx types.
//!
//! - [`confidence`]: noise-angle confidence per transition (pure math).

pub mod confidence;
