//! Trajectory metrics: ATE and RPE with Umeyama alignment (under construction).
