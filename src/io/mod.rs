//! Dataset, trajectory and mesh files.
