//! Mesh metrics: accuracy, completeness, Chamfer distance (under construction).
