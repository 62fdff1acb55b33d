# One region of the fused map as a triangle mesh. A viewer keeps the newest version of each
# chunk id and replaces it when a higher version arrives; an empty chunk deletes the region.

std_msgs/Header header

# The region's id: its integer coordinates in units of chunk_size_m.
int32 chunk_x
int32 chunk_y
int32 chunk_z

# Edge length of a chunk region, metres.
float32 chunk_size_m

# Version of this chunk, increasing every time the region is re-meshed.
uint32 version

# Vertex positions in the header's frame (the map), metres, as x, y, z triples.
float32[] vertices_m

# Unit normals, x, y, z triples, one per vertex (or empty).
float32[] normals

# RGB colours, r, g, b triples, one per vertex (or empty).
uint8[] colors

# Triangles as index triples into the vertices, counter-clockwise seen from outside.
uint32[] triangles
