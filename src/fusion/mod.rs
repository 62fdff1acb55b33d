//! Voxel-hashed TSDF fusion and incremental marching cubes (under construction).
