//! Synthetic endoscopy with exact ground truth.
