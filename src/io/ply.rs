//! PLY meshes: binary little-endian writer; binary little-endian and ASCII reader.
//!
//! Written layout: `vertex` with `float x y z`, optional `float nx ny nz`, optional
//! `uchar red green blue`; `face` with `list uchar int vertex_indices`. The reader takes any
//! scalar property types (Open3D writes `double` coordinates), ignores unknown vertex
//! properties, fan-triangulates polygons and skips other elements.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{IoError, os_error, write_file};
use crate::geometry::TriangleMesh;

/// Writes a binary little-endian PLY with the mesh's normals and colours when present.
pub fn write_ply(path: &Path, mesh: &TriangleMesh) -> Result<(), IoError> {
    mesh.validate().map_err(|message| IoError::Format {
        path: path.to_path_buf(),
        message: format!("refusing to write an invalid mesh: {message}"),
    })?;
    write_file(path, &ply_bytes(mesh))
}

/// The bytes of a binary little-endian PLY file.
pub fn ply_bytes(mesh: &TriangleMesh) -> Vec<u8> {
    let n = mesh.vertices.len();
    let with_normals = n > 0 && mesh.normals.len() == n;
    let with_colors = n > 0 && mesh.colors.len() == n;
    let mut header =
        String::from("ply\nformat binary_little_endian 1.0\ncomment written by edam\n");
    let _ = writeln!(header, "element vertex {n}");
    header.push_str("property float x\nproperty float y\nproperty float z\n");
    if with_normals {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if with_colors {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    let _ = writeln!(header, "element face {}", mesh.triangles.len());
    header.push_str("property list uchar int vertex_indices\nend_header\n");
    let mut out = header.into_bytes();
    out.reserve(n * 27 + mesh.triangles.len() * 13);
    for i in 0..n {
        for c in mesh.vertices[i] {
            out.extend_from_slice(&c.to_le_bytes());
        }
        if with_normals {
            for c in mesh.normals[i] {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        if with_colors {
            out.extend_from_slice(&mesh.colors[i]);
        }
    }
    for t in &mesh.triangles {
        out.push(3);
        for &i in t {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    out
}

/// Reads a PLY mesh file.
pub fn read_ply(path: &Path) -> Result<TriangleMesh, IoError> {
    let bytes = std::fs::read(path).map_err(|e| os_error(path, "cannot read", e))?;
    parse_ply(&bytes, path)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar {
        name: String,
        ty: Scalar,
    },
    List {
        name: String,
        count: Scalar,
        item: Scalar,
    },
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

struct Reader<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    pos: usize,
    ascii_tokens: Option<std::str::SplitAsciiWhitespace<'a>>,
}

impl<'a> Reader<'a> {
    fn err(&self, message: impl Into<String>) -> IoError {
        IoError::Format {
            path: self.path.to_path_buf(),
            message: message.into(),
        }
    }

    /// Refuses an element count that the rest of the file cannot hold, before anything is
    /// allocated for it: a binary record takes at least its scalars and list lengths, an
    /// ASCII one two bytes per value (a digit and a separator).
    fn check_count(&self, element: &Element) -> Result<(), IoError> {
        let remaining = self.bytes.len().saturating_sub(self.pos);
        let per_record = if self.ascii_tokens.is_some() {
            2 * element.properties.len().max(1)
        } else {
            element
                .properties
                .iter()
                .map(|p| match p {
                    Property::Scalar { ty, .. } => ty.size(),
                    Property::List { count, .. } => count.size(),
                })
                .sum::<usize>()
                .max(1)
        };
        let most = remaining / per_record;
        if element.count > most {
            return Err(self.err(format!(
                "the header declares {} '{}' elements, but the {} bytes after it hold at most {most}",
                element.count, element.name, remaining
            )));
        }
        Ok(())
    }

    fn read(&mut self, ty: Scalar) -> Result<f64, IoError> {
        if let Some(tokens) = self.ascii_tokens.as_mut() {
            let tok = tokens.next().ok_or_else(|| IoError::Format {
                path: self.path.to_path_buf(),
                message: "ASCII body ends before all elements were read".into(),
            })?;
            return tok.parse::<f64>().map_err(|_| IoError::Format {
                path: self.path.to_path_buf(),
                message: format!("'{tok}' is not a number in the ASCII body"),
            });
        }
        let n = ty.size();
        let Some(b) = self.bytes.get(self.pos..self.pos + n) else {
            return Err(self.err(format!(
                "file is truncated: binary body ends at byte {} while reading a {ty:?}",
                self.bytes.len()
            )));
        };
        self.pos += n;
        Ok(match ty {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        })
    }
}

/// Adds a header property to the element declared last.
fn add_property(
    elements: &mut [Element],
    line_no: usize,
    property: Property,
) -> Result<(), String> {
    let element = elements
        .last_mut()
        .ok_or_else(|| format!("header line {line_no}: property before any element"))?;
    element.properties.push(property);
    Ok(())
}

/// Parses PLY bytes; `path` names the source in errors.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<TriangleMesh, IoError> {
    let fmt_err = |message: String| IoError::Format {
        path: PathBuf::from(path),
        message,
    };
    let end_marker = b"end_header";
    let header_end = bytes
        .windows(end_marker.len())
        .position(|w| w == end_marker)
        .ok_or_else(|| fmt_err("no 'end_header' line: not a PLY file".into()))?;
    let mut body_start = header_end + end_marker.len();
    // The header line ends with \n (or \r\n).
    while body_start < bytes.len() && bytes[body_start] != b'\n' {
        body_start += 1;
    }
    body_start += 1;
    let header = std::str::from_utf8(&bytes[..header_end])
        .map_err(|_| fmt_err("header is not text".into()))?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err(fmt_err("first line is not 'ply'".into()));
    }
    let mut ascii = None;
    let mut elements: Vec<Element> = Vec::new();
    for (i, line) in lines.enumerate() {
        let tokens: Vec<&str> = line.split_whitespace().collect();
        let line_no = i + 2;
        match tokens.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", "ascii", _] => ascii = Some(true),
            ["format", "binary_little_endian", _] => ascii = Some(false),
            ["format", other, ..] => {
                return Err(fmt_err(format!(
                    "header line {line_no}: format '{other}' is not supported (ascii or binary_little_endian)"
                )));
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count.parse().map_err(|_| {
                    fmt_err(format!(
                        "header line {line_no}: element count '{count}' is not a number"
                    ))
                })?,
                properties: Vec::new(),
            }),
            ["property", "list", count, item, name] => {
                let (Some(count), Some(item)) = (Scalar::parse(count), Scalar::parse(item)) else {
                    return Err(fmt_err(format!(
                        "header line {line_no}: unknown list types"
                    )));
                };
                let name = name.to_string();
                add_property(&mut elements, line_no, Property::List { name, count, item })
                    .map_err(fmt_err)?;
            }
            ["property", ty, name] => {
                let ty = Scalar::parse(ty).ok_or_else(|| {
                    fmt_err(format!("header line {line_no}: unknown type '{ty}'"))
                })?;
                let name = name.to_string();
                add_property(&mut elements, line_no, Property::Scalar { name, ty })
                    .map_err(fmt_err)?;
            }
            _ => {
                return Err(fmt_err(format!(
                    "header line {line_no}: cannot parse '{line}'"
                )));
            }
        }
    }
    let ascii = ascii.ok_or_else(|| fmt_err("no 'format' line in the header".into()))?;
    let body = bytes.get(body_start..).unwrap_or(&[]);
    let mut reader = Reader {
        path,
        bytes: body,
        pos: 0,
        ascii_tokens: None,
    };
    if ascii {
        let text =
            std::str::from_utf8(body).map_err(|_| fmt_err("ASCII body is not text".into()))?;
        reader.ascii_tokens = Some(text.split_ascii_whitespace());
    }
    let mut mesh = TriangleMesh::default();
    for element in &elements {
        match element.name.as_str() {
            "vertex" => read_vertices(&mut reader, element, &mut mesh)?,
            "face" => read_faces(&mut reader, element, &mut mesh)?,
            // An element without properties holds no bytes, whatever its count says: looping
            // over a count of 10^18 would hang.
            _ if element.properties.is_empty() => {}
            _ => {
                reader.check_count(element)?;
                for _ in 0..element.count {
                    for p in &element.properties {
                        match p {
                            Property::Scalar { ty, .. } => {
                                reader.read(*ty)?;
                            }
                            Property::List { count, item, .. } => {
                                let n = reader.read(*count)? as usize;
                                for _ in 0..n {
                                    reader.read(*item)?;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    mesh.validate().map_err(fmt_err)?;
    Ok(mesh)
}

fn read_vertices(
    reader: &mut Reader<'_>,
    element: &Element,
    mesh: &mut TriangleMesh,
) -> Result<(), IoError> {
    let index_of = |n: &str| {
        element
            .properties
            .iter()
            .position(|p| matches!(p, Property::Scalar { name, .. } if name == n))
    };
    let xyz = [index_of("x"), index_of("y"), index_of("z")];
    if xyz.iter().any(Option::is_none) {
        return Err(reader.err("vertex element lacks x, y or z"));
    }
    let nrm = [index_of("nx"), index_of("ny"), index_of("nz")];
    let has_normals = nrm.iter().all(Option::is_some);
    let rgb = [index_of("red"), index_of("green"), index_of("blue")];
    let has_colors = rgb.iter().all(Option::is_some);
    let mut values = vec![0.0f64; element.properties.len()];
    reader.check_count(element)?;
    mesh.vertices.reserve(element.count);
    for _ in 0..element.count {
        for (k, p) in element.properties.iter().enumerate() {
            match p {
                Property::Scalar { ty, .. } => values[k] = reader.read(*ty)?,
                Property::List { .. } => {
                    return Err(reader.err("list properties on vertices are not supported"));
                }
            }
        }
        let get = |idx: [Option<usize>; 3]| idx.map(|i| i.map_or(0.0, |i| values[i]));
        let v = get(xyz);
        mesh.vertices.push(v.map(|c| c as f32));
        if has_normals {
            mesh.normals.push(get(nrm).map(|c| c as f32));
        }
        if has_colors {
            mesh.colors
                .push(get(rgb).map(|c| c.clamp(0.0, 255.0) as u8));
        }
    }
    Ok(())
}

fn read_faces(
    reader: &mut Reader<'_>,
    element: &Element,
    mesh: &mut TriangleMesh,
) -> Result<(), IoError> {
    reader.check_count(element)?;
    mesh.triangles.reserve(element.count);
    for f in 0..element.count {
        for p in &element.properties {
            match p {
                Property::List { name, count, item }
                    if name == "vertex_indices" || name == "vertex_index" =>
                {
                    let n = reader.read(*count)? as usize;
                    let mut idx = [0u32; 3];
                    let mut first = 0u32;
                    for k in 0..n {
                        let v = reader.read(*item)?;
                        if v < 0.0 {
                            return Err(reader.err(format!("face {f} has a negative vertex index")));
                        }
                        let v = v as u32;
                        // Fan triangulation: (0, k-1, k) for k >= 2.
                        match k {
                            0 => first = v,
                            1 => idx[1] = v,
                            _ => {
                                idx[0] = first;
                                idx[2] = v;
                                mesh.triangles.push(idx);
                                idx[1] = v;
                            }
                        }
                    }
                    if n < 3 {
                        return Err(
                            reader.err(format!("face {f} has {n} vertices, expected at least 3"))
                        );
                    }
                }
                Property::List { count, item, .. } => {
                    let n = reader.read(*count)? as usize;
                    for _ in 0..n {
                        reader.read(*item)?;
                    }
                }
                Property::Scalar { ty, .. } => {
                    reader.read(*ty)?;
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad() -> TriangleMesh {
        TriangleMesh {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.5],
            ],
            normals: vec![[0.0, 0.0, 1.0]; 4],
            colors: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn binary_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("m.ply");
        write_ply(&p, &quad()).expect("write");
        assert_eq!(read_ply(&p).expect("read"), quad());
    }

    #[test]
    fn reads_ascii_with_doubles_and_quads() {
        let text = "ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\n\
                    property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
                    element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                    0 0 0 1 2 3\n1 0 0 1 2 3\n1 1 0 1 2 3\n0 1 0 1 2 3\n4 0 1 2 3\n";
        let m = parse_ply(text.as_bytes(), Path::new("a.ply")).expect("parses");
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.colors[0], [1, 2, 3]);
        assert!(m.normals.is_empty());
    }

    /// The abort found by hand (`memory allocation of 1199999999999988 bytes failed`): a
    /// header that claims more vertices or faces than the file holds is refused before any
    /// allocation, in both encodings.
    #[test]
    fn a_header_count_larger_than_the_file_is_refused_without_allocating() {
        for format in ["binary_little_endian", "ascii"] {
            for (v, f) in [("99999999999999", "0"), ("3", "99999999999999")] {
                let text = format!(
                    "ply\nformat {format} 1.0\nelement vertex {v}\nproperty float x\nproperty float y\n\
                     property float z\nelement face {f}\nproperty list uchar int vertex_indices\n\
                     end_header\n0 0 0 1 0 0 0 1 0 0 0 0 0 0 0 0 0 0 0 0\n"
                );
                let err = parse_ply(text.as_bytes(), Path::new("huge.ply"))
                    .expect_err("must be refused")
                    .to_string();
                assert!(
                    err.contains("huge.ply") && err.contains("declares 99999999999999"),
                    "{format} {v} {f}: {err}"
                );
            }
        }
    }

    /// Found while writing the fuzz target: an element other than vertex and face with a
    /// count of 10^18 was looped over record by record (without properties, 10^18 empty
    /// iterations unless the optimiser removed them; with properties, until the body ended).
    /// Both are now answered at once.
    #[test]
    fn a_huge_count_of_another_element_is_answered_at_once() {
        for (props, ok) in [("", true), ("property int a\n", false)] {
            let text = format!(
                "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n\
                 property float y\nproperty float z\nelement edge 999999999999999999\n{props}\
                 end_header\n"
            );
            let start = std::time::Instant::now();
            let result = parse_ply(text.as_bytes(), Path::new("edge.ply"));
            assert!(start.elapsed().as_secs() < 2, "took {:?}", start.elapsed());
            match result {
                Ok(m) => assert!(ok && m.vertices.is_empty()),
                Err(e) => assert!(
                    !ok && e.to_string().contains("declares 999999999999999999 'edge'"),
                    "{e}"
                ),
            }
        }
    }

    #[test]
    fn truncated_and_bad_files_are_refused() {
        let bytes = ply_bytes(&quad());
        let err = parse_ply(&bytes[..bytes.len() - 5], Path::new("cut.ply")).unwrap_err();
        assert!(
            err.to_string().contains("cut.ply") && err.to_string().contains("truncated"),
            "{err}"
        );
        let err = parse_ply(b"hello", Path::new("x.ply")).unwrap_err();
        assert!(err.to_string().contains("not a PLY"), "{err}");
        let big = b"ply\nformat binary_big_endian 1.0\nelement vertex 0\nend_header\n";
        assert!(
            parse_ply(big, Path::new("b.ply"))
                .unwrap_err()
                .to_string()
                .contains("big_endian")
        );
        let bad_index = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                         property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
                         0 0 0\n3 0 0 7\n";
        let err = parse_ply(bad_index.as_bytes(), Path::new("i.ply")).unwrap_err();
        assert!(err.to_string().contains("index"), "{err}");
    }
}
