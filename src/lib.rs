//! deep_ibvs: image-based visual servoing of a Parrot Bebop 2 with the
//! target's corners found by a CNN.
//!
//! Layers, each depending only on the ones above it in this list:
//! - [`ibvs`]: pure math (nalgebra only);
//! - [`plant`]: quadrotor dynamics, onboard controller, worlds and a
//!   pure-Rust camera renderer (no ROS, no OpenCV);
//! - [`perception`]: the detector trait and its implementations;
//! - [`sim`]: the closed-loop experiment that ties them together;
//! - [`servo`]: the servo as a plain algorithm (image in, command out);
//! - [`ros`]: message conversion and the node shells (rosrust).

pub mod cli;
pub mod dataset;
pub mod ibvs;
pub mod image;
pub mod perception;
pub mod plant;
pub mod ros;
pub mod servo;
pub mod sim;
