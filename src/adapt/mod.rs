//! `skyfix adapt`: an embedding adapted to the region, fitted on the gallery's own epochs.

pub mod kmeans;
pub mod linalg;
