//! Photometric keyframe tracker (EDaM section 5) (under construction).
