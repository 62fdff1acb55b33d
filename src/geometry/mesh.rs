//! Indexed triangle meshes with optional per-vertex normals and colours.

use nalgebra::Vector3;

/// An indexed triangle mesh in metres, in whatever frame its producer names.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriangleMesh {
    /// Vertex positions, metres.
    pub vertices: Vec<[f32; 3]>,
    /// Unit normals, one per vertex, or empty.
    pub normals: Vec<[f32; 3]>,
    /// RGB colours, one per vertex, or empty.
    pub colors: Vec<[u8; 3]>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from the outside.
    pub triangles: Vec<[u32; 3]>,
}

impl TriangleMesh {
    /// Bytes its arrays hold (their capacity), for memory accounting.
    pub fn heap_bytes(&self) -> usize {
        self.vertices.capacity() * 12
            + self.normals.capacity() * 12
            + self.colors.capacity() * 3
            + self.triangles.capacity() * 12
    }

    /// The mesh moved by `to_from_mesh` (vertices and normals; colours and triangles kept).
    pub fn transformed(&self, to_from_mesh: &crate::geometry::Pose) -> TriangleMesh {
        let r = to_from_mesh.rotation.to_rotation_matrix().into_inner();
        let t = to_from_mesh.translation.vector;
        let apply = |v: &[f32; 3], with_t: bool| -> [f32; 3] {
            let p = Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64);
            let q = if with_t { r * p + t } else { r * p };
            [q.x as f32, q.y as f32, q.z as f32]
        };
        TriangleMesh {
            vertices: self.vertices.iter().map(|v| apply(v, true)).collect(),
            normals: self.normals.iter().map(|n| apply(n, false)).collect(),
            colors: self.colors.clone(),
            triangles: self.triangles.clone(),
        }
    }

    /// Checks that normals and colours are either absent or one per vertex and that every
    /// index is in range. Returns a description of the first problem.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.vertices.len();
        if !self.normals.is_empty() && self.normals.len() != n {
            return Err(format!("{} normals for {n} vertices", self.normals.len()));
        }
        if !self.colors.is_empty() && self.colors.len() != n {
            return Err(format!("{} colours for {n} vertices", self.colors.len()));
        }
        for (i, t) in self.triangles.iter().enumerate() {
            if t.iter().any(|&v| v as usize >= n) {
                return Err(format!("triangle {i} has index {t:?} >= {n} vertices"));
            }
        }
        Ok(())
    }

    /// The total surface area, square metres.
    pub fn area_m2(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| {
                    let v = self.vertices[i as usize];
                    Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
                });
                0.5 * (b - a).cross(&(c - a)).norm()
            })
            .sum()
    }

    /// Appends another mesh, re-indexing its triangles. Attribute arrays are kept only if both
    /// meshes have them.
    pub fn append(&mut self, other: &TriangleMesh) {
        let offset = self.vertices.len() as u32;
        let keep_normals = self.normals.len() == self.vertices.len()
            && other.normals.len() == other.vertices.len();
        let keep_colors =
            self.colors.len() == self.vertices.len() && other.colors.len() == other.vertices.len();
        self.vertices.extend_from_slice(&other.vertices);
        if keep_normals {
            self.normals.extend_from_slice(&other.normals);
        } else {
            self.normals.clear();
        }
        if keep_colors {
            self.colors.extend_from_slice(&other.colors);
        } else {
            self.colors.clear();
        }
        self.triangles
            .extend(other.triangles.iter().map(|t| t.map(|i| i + offset)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_and_validation() {
        let mut m = TriangleMesh {
            vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            triangles: vec![[0, 1, 2]],
            ..Default::default()
        };
        assert!((m.area_m2() - 0.5).abs() < 1e-12);
        assert!(m.validate().is_ok());
        let copy = m.clone();
        m.append(&copy);
        assert_eq!(m.triangles[1], [3, 4, 5]);
        m.triangles.push([0, 1, 9]);
        assert!(m.validate().unwrap_err().contains("triangle 2"));
    }
}
