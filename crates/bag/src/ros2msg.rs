//! ROS 2 message definitions (MCAP schema encoding `ros2msg`) and a CDR
//! reader that takes one numeric field out of a message by a dotted path.
//!
//! A `ros2msg` schema is the root type's `.msg` text followed by the
//! definitions it depends on, each after a line of `=` and a line
//! `MSG: pkg/Type`. Comments, constants (`T NAME=value`) and default values
//! are allowed and ignored. Types: `bool byte char int8 uint8 int16 uint16
//! int32 uint32 int64 uint64 float32 float64 string`, bounded strings
//! (`string<=N`), nested types (`pkg/Type`, `pkg/msg/Type`, or a bare `Type`
//! of the same package), and arrays (`T[N]`, `T[]`, `T[<=N]`).
//!
//! CDR (XCDR1, what ROS 2 writes): a 4-byte encapsulation header (`00 01`
//! little endian, `00 00` big endian), then the fields in order, each
//! primitive aligned to its size from the end of the header; a string is a
//! `u32` length (with its NUL) and the bytes; a sequence a `u32` count and
//! the elements; a fixed array only the elements.
//!
//! Why our own: the crates that decode ROS 2 messages dynamically were
//! checked first. `ros2_message` (0.0.5) reads little-endian CDR only and
//! calls itself untested; `re_ros_msg` and `re_cdr` are the rerun viewer's
//! internal MCAP importers (anyhow errors, whole messages decoded into
//! values, versioned with rerun, and absent from a build without the
//! viewer); `mcap2arrow-ros2msg` decodes to Arrow. What `fit --mcap` needs
//! is one numeric field per message, resolved once against the definition
//! (so a wrong path is an error naming the fields there are) and read
//! without building the message: this module, tested here and against
//! bags written by Python's `rosbags` (tests/integration/bags.rs).

use std::collections::HashMap;

/// What went wrong with a definition, a path or a message.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MsgError {
    #[error("message definition of {ty}, line `{line}`: {why}")]
    Definition {
        ty: String,
        line: String,
        why: String,
    },
    #[error("type {ty}, used by {by}, has no definition in the schema")]
    UnknownType { ty: String, by: String },
    #[error("{ty} has no field `{field}` (its fields: {})", fields.join(", "))]
    NoField {
        ty: String,
        field: String,
        fields: Vec<String>,
    },
    #[error("field `{path}` is {ty}, not a number")]
    NotNumeric { path: String, ty: String },
    #[error("field path `{path}`: {why}")]
    Path { path: String, why: String },
    #[error("CDR does not decode: {0}")]
    Cdr(String),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Prim {
    Bool,
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Prim {
    fn parse(name: &str) -> Option<Prim> {
        Some(match name {
            "bool" => Prim::Bool,
            "int8" => Prim::I8,
            "uint8" | "byte" | "char" => Prim::U8,
            "int16" => Prim::I16,
            "uint16" => Prim::U16,
            "int32" => Prim::I32,
            "uint32" => Prim::U32,
            "int64" => Prim::I64,
            "uint64" => Prim::U64,
            "float32" => Prim::F32,
            "float64" => Prim::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Prim::Bool | Prim::I8 | Prim::U8 => 1,
            Prim::I16 | Prim::U16 => 2,
            Prim::I32 | Prim::U32 | Prim::F32 => 4,
            Prim::I64 | Prim::U64 | Prim::F64 => 8,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Base {
    Prim(Prim),
    String,
    Nested(String),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Array {
    One,
    Fixed(usize),
    /// `T[]` (None) or `T[<=N]`.
    Seq(Option<usize>),
}

#[derive(Debug, Clone, PartialEq)]
struct Field {
    name: String,
    base: Base,
    array: Array,
    /// The type as written, for messages.
    written: String,
    /// The element's type id in a type description (REP 2011: `char` and
    /// `byte` are their own, a bounded string is 21), and the bound of a
    /// bounded string.
    type_id: u8,
    string_capacity: usize,
}

/// The parsed definitions of one schema: the root type and every type it uses.
#[derive(Debug, Clone)]
pub struct MsgDefs {
    root: String,
    types: HashMap<String, Vec<Field>>,
}

/// `pkg/msg/Type` and `pkg/Type` name the same type.
pub(crate) fn normalise(name: &str) -> String {
    match name.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, "msg", ty] => format!("{pkg}/{ty}"),
        _ => name.to_string(),
    }
}

/// `pkg/Type` as ROS 2 names an interface, `pkg/msg/Type`.
pub(crate) fn interface_name(ty: &str) -> String {
    match ty.split_once('/') {
        Some((pkg, name)) if !name.contains('/') => format!("{pkg}/msg/{name}"),
        _ => ty.to_string(),
    }
}

fn package(ty: &str) -> &str {
    ty.split('/').next().unwrap_or("")
}

impl MsgDefs {
    /// Parses a `ros2msg` schema whose root type is `name` (e.g.
    /// `nav_msgs/msg/Odometry`).
    pub fn parse(name: &str, text: &str) -> Result<MsgDefs, MsgError> {
        let root = normalise(name.trim());
        let mut types = HashMap::new();
        let mut current = root.clone();
        let mut fields = Vec::new();
        for raw in text.lines() {
            let line = raw.trim();
            if line.len() >= 3 && line.chars().all(|c| c == '=') {
                if !current.is_empty() {
                    types.insert(std::mem::take(&mut current), std::mem::take(&mut fields));
                }
                continue;
            }
            if let Some(ty) = line.strip_prefix("MSG:") {
                current = normalise(ty.trim());
                continue;
            }
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            if current.is_empty() {
                return Err(MsgError::Definition {
                    ty: root.clone(),
                    line: line.to_string(),
                    why: "a definition after a `===` line must start with `MSG: pkg/Type`".into(),
                });
            }
            if let Some(f) = parse_field(&current, line)? {
                fields.push(f);
            }
        }
        if !current.is_empty() {
            types.insert(current, fields);
        }
        let defs = MsgDefs { root, types };
        defs.check_references()?;
        Ok(defs)
    }

    fn check_references(&self) -> Result<(), MsgError> {
        for (ty, fields) in &self.types {
            for f in fields {
                if let Base::Nested(n) = &f.base {
                    if !self.types.contains_key(n) {
                        return Err(MsgError::UnknownType {
                            ty: n.clone(),
                            by: ty.clone(),
                        });
                    }
                }
            }
        }
        if !self.types.contains_key(&self.root) {
            return Err(MsgError::UnknownType {
                ty: self.root.clone(),
                by: "the schema".into(),
            });
        }
        Ok(())
    }

    /// The root type, `pkg/Type`.
    pub fn root(&self) -> &str {
        &self.root
    }

    /// The root type as ROS 2 names it, `pkg/msg/Type`.
    pub fn type_name(&self) -> String {
        interface_name(&self.root)
    }

    /// The root type's hash as ROS 2 computes it (REP 2011, `RIHS01_` and
    /// the SHA-256 of the type description in JSON): what rmw_zenoh puts
    /// in its key expressions and liveliness tokens, and rosbag2 in its
    /// metadata.
    pub fn rihs01(&self) -> String {
        use sha2::Digest;
        // The root's description and those of every type it reaches,
        // the latter sorted by name; serialised as Python's json.dumps
        // does by default (", " and ": " separators).
        let mut reached = std::collections::BTreeSet::new();
        self.reach(&self.root, &mut reached);
        reached.remove(&interface_name(&self.root));
        let mut json = String::from("{\"type_description\": ");
        self.describe(&self.root, &mut json);
        json.push_str(", \"referenced_type_descriptions\": [");
        for (i, name) in reached.iter().enumerate() {
            if i > 0 {
                json.push_str(", ");
            }
            self.describe(&normalise(name), &mut json);
        }
        json.push_str("]}");
        let digest = sha2::Sha256::digest(json.as_bytes());
        let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
        format!("RIHS01_{hex}")
    }

    /// The `pkg/msg/Type` names of every type `ty` uses, itself included.
    fn reach(&self, ty: &str, out: &mut std::collections::BTreeSet<String>) {
        if !out.insert(interface_name(ty)) {
            return;
        }
        for f in &self.types[ty] {
            if let Base::Nested(n) = &f.base {
                self.reach(n, out);
            }
        }
    }

    /// One type's description, as JSON.
    fn describe(&self, ty: &str, json: &mut String) {
        use std::fmt::Write;
        let empty = [Field {
            name: "structure_needs_at_least_one_member".into(),
            base: Base::Prim(Prim::U8),
            array: Array::One,
            written: "uint8".into(),
            type_id: 3,
            string_capacity: 0,
        }];
        let fields = match self.types[ty].as_slice() {
            [] => &empty[..],
            f => f,
        };
        let _ = write!(
            json,
            "{{\"type_name\": \"{}\", \"fields\": [",
            interface_name(ty)
        );
        for (i, f) in fields.iter().enumerate() {
            let (increment, capacity) = match f.array {
                Array::One => (0, 0),
                Array::Fixed(n) => (48, n),
                Array::Seq(Some(n)) => (96, n),
                Array::Seq(None) => (144, 0),
            };
            let nested = match &f.base {
                Base::Nested(n) => interface_name(n),
                _ => String::new(),
            };
            let _ = write!(
                json,
                "{}{{\"name\": \"{}\", \"type\": {{\"type_id\": {}, \"capacity\": {capacity}, \"string_capacity\": {}, \"nested_type_name\": \"{nested}\"}}}}",
                if i > 0 { ", " } else { "" },
                f.name,
                increment + f.type_id as usize,
                f.string_capacity,
            );
        }
        json.push_str("]}");
    }

    /// Whether the root type has a `header` field of type `std_msgs/Header`.
    pub fn has_header(&self) -> bool {
        self.types[&self.root].iter().any(|f| {
            f.name == "header"
                && f.array == Array::One
                && f.base == Base::Nested("std_msgs/Header".into())
        })
    }

    /// Resolves a dotted field path (`twist.twist.linear.x`, `data`,
    /// `pose.covariance[0]`) to a numeric field.
    pub fn path(&self, path: &str) -> Result<FieldPath, MsgError> {
        let bad = |why: &str| MsgError::Path {
            path: path.to_string(),
            why: why.to_string(),
        };
        if path.is_empty() {
            return Err(bad("empty"));
        }
        let mut steps = Vec::new();
        let mut ty = self.root.clone();
        let parts: Vec<&str> = path.split('.').collect();
        for (k, part) in parts.iter().enumerate() {
            let (name, index) = match part.split_once('[') {
                Some((n, rest)) => {
                    let i = rest
                        .strip_suffix(']')
                        .and_then(|i| i.parse::<usize>().ok())
                        .ok_or_else(|| bad(&format!("`{part}`: an index is `name[N]`")))?;
                    (n, Some(i))
                }
                None => (*part, None),
            };
            let fields = &self.types[&ty];
            let Some(pos) = fields.iter().position(|f| f.name == name) else {
                return Err(MsgError::NoField {
                    ty: ty.clone(),
                    field: name.to_string(),
                    fields: fields.iter().map(|f| f.name.clone()).collect(),
                });
            };
            let f = &fields[pos];
            let so_far = parts[..=k].join(".");
            match (f.array, index) {
                (Array::One, Some(_)) => {
                    return Err(bad(&format!("`{name}` ({}) is not an array", f.written)))
                }
                (Array::Fixed(n), Some(i)) if i >= n => {
                    return Err(bad(&format!(
                        "index {i} is out of `{name}` ({})",
                        f.written
                    )))
                }
                (Array::Fixed(_) | Array::Seq(_), None) => {
                    return Err(MsgError::NotNumeric {
                        path: so_far,
                        ty: format!("{} (an array: index it, `{name}[0]`)", f.written),
                    })
                }
                _ => {}
            }
            steps.push(Step {
                ty: ty.clone(),
                field: pos,
                index,
            });
            let last = k + 1 == parts.len();
            match (&f.base, last) {
                (Base::Prim(p), true) => {
                    return Ok(FieldPath {
                        text: path.to_string(),
                        steps,
                        prim: *p,
                    })
                }
                (Base::Nested(n), false) => ty = n.clone(),
                (Base::Nested(_), true) | (Base::String, true) => {
                    return Err(MsgError::NotNumeric {
                        path: so_far,
                        ty: f.written.clone(),
                    })
                }
                (_, false) => {
                    return Err(bad(&format!("`{name}` is {}, it has no fields", f.written)))
                }
            }
        }
        unreachable!("the loop returns on the last part")
    }

    /// Every numeric leaf path of the root type (arrays as `name[0]`), for
    /// error messages and discovery.
    pub fn numeric_paths(&self) -> Vec<String> {
        let mut out = Vec::new();
        self.leaves(&self.root, String::new(), &mut out, 0);
        out
    }

    fn leaves(&self, ty: &str, prefix: String, out: &mut Vec<String>, depth: usize) {
        if depth > 16 {
            return;
        }
        for f in &self.types[ty] {
            let name = match f.array {
                Array::One => format!("{prefix}{}", f.name),
                _ => format!("{prefix}{}[0]", f.name),
            };
            match &f.base {
                Base::Prim(_) => out.push(name),
                Base::Nested(n) => self.leaves(n, format!("{name}."), out, depth + 1),
                Base::String => {}
            }
        }
    }

    /// The value of `path` in one CDR-encoded message.
    pub fn read(&self, path: &FieldPath, data: &[u8]) -> Result<f64, MsgError> {
        let mut c = Cdr::new(data)?;
        for (k, step) in path.steps.iter().enumerate() {
            let fields = &self.types[&step.ty];
            for f in &fields[..step.field] {
                self.skip_field(f, &mut c, 0)?;
            }
            let f = &fields[step.field];
            if let Some(i) = step.index {
                let n = match f.array {
                    Array::Fixed(n) => n,
                    _ => c.u32()? as usize,
                };
                if i >= n {
                    return Err(MsgError::Cdr(format!(
                        "`{}`: index {i}, but the sequence has {n} elements",
                        path.text
                    )));
                }
                for _ in 0..i {
                    self.skip_one(&f.base, &mut c, 0)?;
                }
            }
            if k + 1 == path.steps.len() {
                return c.prim(path.prim);
            }
        }
        unreachable!("a path has at least one step")
    }

    /// A CDR message (little endian) of the root type whose field `path`
    /// is `value` (rounded and saturated for an integer, non-zero for a
    /// bool) and every other field its default: 0, an empty string, an
    /// empty sequence (one that `path` indexes holds what the index needs).
    pub fn write(&self, path: &FieldPath, value: f64) -> Vec<u8> {
        let mut w = CdrWriter {
            out: vec![0x00, 0x01, 0x00, 0x00],
        };
        self.write_type(&self.root, Some((&path.steps, path.prim, value)), &mut w, 0);
        w.out
    }

    fn write_type(
        &self,
        ty: &str,
        on: Option<(&[Step], Prim, f64)>,
        w: &mut CdrWriter,
        depth: usize,
    ) {
        if depth > 32 {
            return;
        }
        for (i, f) in self.types[ty].iter().enumerate() {
            let here = on.filter(|(steps, _, _)| steps.first().is_some_and(|s| s.field == i));
            let n = match f.array {
                Array::One => 1,
                Array::Fixed(n) => n,
                Array::Seq(_) => {
                    let n = here.map_or(0, |(s, _, _)| s[0].index.map_or(0, |i| i + 1));
                    w.prim(Prim::U32, n as f64);
                    n
                }
            };
            for j in 0..n {
                let elem = here.filter(|(s, _, _)| f.array == Array::One || s[0].index == Some(j));
                match (&f.base, elem) {
                    (Base::Prim(p), Some((_, _, v))) => w.prim(*p, v),
                    (Base::Prim(p), None) => w.prim(*p, 0.0),
                    (Base::String, _) => {
                        w.prim(Prim::U32, 1.0);
                        w.out.push(0);
                    }
                    (Base::Nested(n), elem) => {
                        let rest = elem.map(|(s, p, v)| (&s[1..], p, v));
                        self.write_type(n, rest, w, depth + 1);
                    }
                }
            }
        }
    }

    fn skip_field(&self, f: &Field, c: &mut Cdr, depth: usize) -> Result<(), MsgError> {
        let n = match f.array {
            Array::One => return self.skip_one(&f.base, c, depth),
            Array::Fixed(n) => n,
            Array::Seq(_) => c.u32()? as usize,
        };
        if let Base::Prim(p) = f.base {
            if n > 0 {
                c.align(p.size());
                c.take(n.checked_mul(p.size()).ok_or_else(|| too_long(n))?)?;
            }
            return Ok(());
        }
        for _ in 0..n {
            self.skip_one(&f.base, c, depth)?;
        }
        Ok(())
    }

    fn skip_one(&self, base: &Base, c: &mut Cdr, depth: usize) -> Result<(), MsgError> {
        match base {
            Base::Prim(p) => {
                c.align(p.size());
                c.take(p.size())?;
            }
            Base::String => {
                let n = c.u32()? as usize;
                c.take(n)?;
            }
            Base::Nested(ty) => {
                if depth > 32 {
                    return Err(MsgError::Cdr(format!("{ty} nests deeper than 32 levels")));
                }
                for f in &self.types[ty] {
                    self.skip_field(f, c, depth + 1)?;
                }
            }
        }
        Ok(())
    }
}

fn too_long(n: usize) -> MsgError {
    MsgError::Cdr(format!(
        "an array of {n} elements is longer than the message"
    ))
}

fn parse_field(ty: &str, line: &str) -> Result<Option<Field>, MsgError> {
    let err = |why: &str| MsgError::Definition {
        ty: ty.to_string(),
        line: line.to_string(),
        why: why.to_string(),
    };
    let mut tokens = line.split_whitespace();
    let written = tokens.next().ok_or_else(|| err("empty"))?;
    let name = tokens.next().ok_or_else(|| err("a field is `type name`"))?;
    // A constant: `int32 NAME=1` or `int32 NAME = 1`.
    if name.contains('=') || tokens.next().is_some_and(|t| t.starts_with('=')) {
        return Ok(None);
    }
    let (base, array) = match written.split_once('[') {
        Some((b, rest)) => {
            let inner = rest
                .strip_suffix(']')
                .ok_or_else(|| err("an array type is `T[N]`, `T[]` or `T[<=N]`"))?;
            let array = if inner.is_empty() {
                Array::Seq(None)
            } else if let Some(n) = inner.strip_prefix("<=") {
                Array::Seq(Some(n.parse().map_err(|_| {
                    err(&format!("sequence bound `{n}` is not a number"))
                })?))
            } else {
                Array::Fixed(
                    inner
                        .parse()
                        .map_err(|_| err(&format!("array size `{inner}` is not a number")))?,
                )
            };
            (b, array)
        }
        None => (written, Array::One),
    };
    let (base, string_capacity) = match base.split_once("<=") {
        Some((b, n)) => (
            b,
            n.parse()
                .map_err(|_| err(&format!("string bound `{n}` is not a number")))?,
        ),
        None => (base, 0),
    };
    let type_id = match (base, string_capacity) {
        ("string", n) if n > 0 => 21,
        (name, _) => type_id(name),
    };
    let base = if let Some(p) = Prim::parse(base) {
        Base::Prim(p)
    } else if base == "string" {
        Base::String
    } else if base == "wstring" {
        return Err(err("wstring is not supported"));
    } else if base.contains('/') {
        Base::Nested(normalise(base))
    } else if base == "Header" {
        Base::Nested("std_msgs/Header".into())
    } else if base.chars().next().is_some_and(|c| c.is_ascii_uppercase()) {
        Base::Nested(format!("{}/{base}", package(ty)))
    } else {
        return Err(err(&format!("unknown type `{base}`")));
    };
    Ok(Some(Field {
        name: name.to_string(),
        base,
        array,
        written: written.to_string(),
        type_id,
        string_capacity,
    }))
}

/// A field type's id in a type description (`type_description_interfaces/
/// FieldType`): nested types are 1.
fn type_id(name: &str) -> u8 {
    match name {
        "int8" => 2,
        "uint8" => 3,
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "char" => 13,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        _ => 1,
    }
}

/// A resolved field path: which field to take at each level.
#[derive(Debug, Clone)]
pub struct FieldPath {
    text: String,
    steps: Vec<Step>,
    prim: Prim,
}

impl FieldPath {
    /// The path as given.
    pub fn as_str(&self) -> &str {
        &self.text
    }
}

#[derive(Debug, Clone)]
struct Step {
    ty: String,
    field: usize,
    index: Option<usize>,
}

/// Writes little-endian CDR, aligning each primitive to its size from the
/// end of the 4-byte header.
struct CdrWriter {
    out: Vec<u8>,
}

impl CdrWriter {
    fn prim(&mut self, p: Prim, v: f64) {
        let size = p.size();
        while !(self.out.len() - 4).is_multiple_of(size) {
            self.out.push(0);
        }
        // `as` from f64 rounds toward zero and saturates; round first.
        let r = v.round();
        match p {
            Prim::Bool => self.out.push(u8::from(v != 0.0)),
            Prim::I8 => self.out.extend((r as i8).to_le_bytes()),
            Prim::U8 => self.out.extend((r as u8).to_le_bytes()),
            Prim::I16 => self.out.extend((r as i16).to_le_bytes()),
            Prim::U16 => self.out.extend((r as u16).to_le_bytes()),
            Prim::I32 => self.out.extend((r as i32).to_le_bytes()),
            Prim::U32 => self.out.extend((r as u32).to_le_bytes()),
            Prim::I64 => self.out.extend((r as i64).to_le_bytes()),
            Prim::U64 => self.out.extend((r as u64).to_le_bytes()),
            Prim::F32 => self.out.extend((v as f32).to_le_bytes()),
            Prim::F64 => self.out.extend(v.to_le_bytes()),
        }
    }
}

struct Cdr<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cdr<'a> {
    fn new(data: &'a [u8]) -> Result<Self, MsgError> {
        if data.len() < 4 {
            return Err(MsgError::Cdr(format!(
                "{} bytes, shorter than the 4-byte CDR header",
                data.len()
            )));
        }
        let little = match (data[0], data[1]) {
            (0, 0 | 2) => false,
            (0, 1 | 3) => true,
            (a, b) => {
                return Err(MsgError::Cdr(format!(
                    "encapsulation kind {a:#04x} {b:#04x} is not CDR"
                )))
            }
        };
        Ok(Cdr {
            body: &data[4..],
            pos: 0,
            little,
        })
    }

    fn align(&mut self, n: usize) {
        self.pos = self.pos.div_ceil(n) * n;
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], MsgError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.body.len());
        match end {
            Some(end) => {
                let s = &self.body[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(MsgError::Cdr(format!(
                "needs {n} bytes at offset {}, the message has {}",
                self.pos + 4,
                self.body.len() + 4
            ))),
        }
    }

    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], MsgError> {
        self.align(N);
        let mut b: [u8; N] = self.take(N)?.try_into().expect("N bytes");
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }

    fn u32(&mut self) -> Result<u32, MsgError> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }

    fn prim(&mut self, p: Prim) -> Result<f64, MsgError> {
        Ok(match p {
            Prim::Bool | Prim::U8 => self.bytes::<1>()?[0] as f64,
            Prim::I8 => self.bytes::<1>()?[0] as i8 as f64,
            Prim::I16 => i16::from_le_bytes(self.bytes()?) as f64,
            Prim::U16 => u16::from_le_bytes(self.bytes()?) as f64,
            Prim::I32 => i32::from_le_bytes(self.bytes()?) as f64,
            Prim::U32 => u32::from_le_bytes(self.bytes()?) as f64,
            Prim::I64 => i64::from_le_bytes(self.bytes()?) as f64,
            Prim::U64 => u64::from_le_bytes(self.bytes()?) as f64,
            Prim::F32 => f32::from_le_bytes(self.bytes()?) as f64,
            Prim::F64 => f64::from_le_bytes(self.bytes()?),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ODOM: &str = "std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/PoseWithCovariance
geometry_msgs/Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
================================================================================
MSG: geometry_msgs/TwistWithCovariance
# comment line
geometry_msgs/Twist twist
float64[36] covariance
================================================================================
MSG: geometry_msgs/Twist
Vector3 linear
Vector3 angular
================================================================================
MSG: geometry_msgs/Vector3
uint8 KIND_A=1
float64 x  # trailing comment
float64 y
float64 z
";

    use crate::synthetic::Cdr as W;

    fn odom(sec: i32, nanosec: u32, vx: f64) -> Vec<u8> {
        let mut w = W::new();
        w.i32(sec);
        w.u32(nanosec);
        w.string("odom");
        w.string("base_link");
        for x in [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
            w.f64(x);
        }
        for k in 0..36 {
            w.f64(k as f64);
        }
        for x in [vx, 0.1, 0.2, 0.0, 0.0, 0.3] {
            w.f64(x);
        }
        for k in 0..36 {
            w.f64(100.0 + k as f64);
        }
        w.0
    }

    #[test]
    fn writes_the_bytes_rosbags_writes() {
        use sha2::Digest;
        let f64 = crate::builtin("std_msgs/msg/Float64").unwrap().unwrap();
        let data = f64.path("data").unwrap();
        let mut want = vec![0, 1, 0, 0];
        want.extend(1234.5f64.to_le_bytes());
        assert_eq!(f64.write(&data, 1234.5), want);
        // rosbags 0.11.9 serialize_cdr of an Odometry of zeros and empty
        // strings but twist.twist.linear.x = 1.5: 708 bytes, this SHA-256.
        let odom = crate::builtin("nav_msgs/msg/Odometry").unwrap().unwrap();
        let vx = odom.path("twist.twist.linear.x").unwrap();
        let bytes = odom.write(&vx, 1.5);
        assert_eq!(bytes.len(), 708);
        let hex: String = (sha2::Sha256::digest(&bytes).iter())
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(
            hex,
            "1bff1e5813365a9109de56a6a706dd21da035806cbdc779df3b5d9530c891c7c"
        );
        assert_eq!(odom.read(&vx, &bytes).unwrap(), 1.5);
        // Integers round and saturate; a sequence holds what its index needs.
        let defs = MsgDefs::parse("t/msg/T", "int8 a\nfloat32[] b\nstring s\n").unwrap();
        let a = defs.path("a").unwrap();
        assert_eq!(defs.read(&a, &defs.write(&a, 2.6)).unwrap(), 3.0);
        assert_eq!(defs.read(&a, &defs.write(&a, 1e9)).unwrap(), 127.0);
        let b2 = defs.path("b[2]").unwrap();
        assert_eq!(defs.read(&b2, &defs.write(&b2, 0.25)).unwrap(), 0.25);
    }

    #[test]
    fn reads_nested_fields_after_strings_and_arrays() {
        let defs = MsgDefs::parse("nav_msgs/msg/Odometry", ODOM).unwrap();
        assert!(defs.has_header());
        let msg = odom(12, 500_000_000, 1.25);
        let read = |p: &str| defs.read(&defs.path(p).unwrap(), &msg).unwrap();
        assert_eq!(read("twist.twist.linear.x"), 1.25);
        assert_eq!(read("twist.twist.angular.z"), 0.3);
        assert_eq!(read("header.stamp.sec"), 12.0);
        assert_eq!(read("header.stamp.nanosec"), 5e8);
        assert_eq!(read("pose.pose.orientation.w"), 1.0);
        assert_eq!(read("pose.covariance[35]"), 35.0);
        assert_eq!(read("twist.covariance[2]"), 102.0);
    }

    #[test]
    fn names_what_a_path_gets_wrong() {
        let defs = MsgDefs::parse("nav_msgs/msg/Odometry", ODOM).unwrap();
        let e = defs.path("twist.twist.linar.x").unwrap_err();
        assert_eq!(
            e.to_string(),
            "geometry_msgs/Twist has no field `linar` (its fields: linear, angular)"
        );
        let e = defs.path("child_frame_id").unwrap_err();
        assert!(matches!(e, MsgError::NotNumeric { .. }), "{e}");
        assert!(e.to_string().contains("string"), "{e}");
        let e = defs.path("twist.twist").unwrap_err();
        assert!(e.to_string().contains("not a number"), "{e}");
        let e = defs.path("pose.covariance").unwrap_err();
        assert!(e.to_string().contains("covariance[0]"), "{e}");
        assert!(defs.path("pose.covariance[36]").is_err());
        assert!(defs
            .numeric_paths()
            .contains(&"twist.twist.linear.x".to_string()));
    }

    #[test]
    fn sequences_bounded_types_and_big_endian() {
        let text = "int32[] counts\nstring<=8 name\nfloat32[<=3] f\nuint8 flag\nfloat64 value\n";
        let defs = MsgDefs::parse("my_pkg/msg/Thing", text).unwrap();
        assert!(!defs.has_header());
        let mut w = W::new();
        w.u32(2);
        w.i32(-1);
        w.i32(7);
        w.string("ab");
        w.u32(1);
        w.0.extend(2.5f32.to_le_bytes());
        w.0.push(1);
        w.f64(-4.5);
        let p = defs.path("value").unwrap();
        assert_eq!(defs.read(&p, &w.0).unwrap(), -4.5);
        assert_eq!(
            defs.read(&defs.path("counts[1]").unwrap(), &w.0).unwrap(),
            7.0
        );
        assert_eq!(defs.read(&defs.path("flag").unwrap(), &w.0).unwrap(), 1.0);
        let e = defs
            .read(&defs.path("counts[2]").unwrap(), &w.0)
            .unwrap_err();
        assert!(e.to_string().contains("2 elements"), "{e}");

        let defs = MsgDefs::parse("std_msgs/msg/Float64", "float64 data").unwrap();
        let mut be = vec![0, 0, 0, 0];
        be.extend(3.5f64.to_be_bytes());
        assert_eq!(defs.read(&defs.path("data").unwrap(), &be).unwrap(), 3.5);
    }

    #[test]
    fn truncated_and_foreign_payloads_are_errors() {
        let defs = MsgDefs::parse("nav_msgs/msg/Odometry", ODOM).unwrap();
        let p = defs.path("twist.twist.linear.x").unwrap();
        let msg = odom(1, 0, 1.0);
        for cut in [0, 3, 20, msg.len() - 335] {
            let e = defs.read(&p, &msg[..cut]).unwrap_err();
            assert!(matches!(e, MsgError::Cdr(_)), "{e}");
        }
        let mut bad = msg.clone();
        bad[0] = 7;
        assert!(defs.read(&p, &bad).is_err());
        // A huge string length does not allocate or panic.
        let mut w = W::new();
        w.i32(0);
        w.u32(0);
        w.u32(u32::MAX);
        assert!(defs.read(&p, &w.0).is_err());
    }

    #[test]
    fn definitions_that_do_not_parse() {
        let e = MsgDefs::parse("a/msg/B", "Missing m\n").unwrap_err();
        assert_eq!(
            e,
            MsgError::UnknownType {
                ty: "a/Missing".into(),
                by: "a/B".into()
            }
        );
        assert!(MsgDefs::parse("a/msg/B", "float64[x] m").is_err());
        assert!(MsgDefs::parse("a/msg/B", "float64").is_err());
        assert!(MsgDefs::parse("a/msg/B", "wstring w").is_err());
        let e = MsgDefs::parse("a/msg/B", "float64 x\n====\nfloat64 y\n").unwrap_err();
        assert!(e.to_string().contains("MSG:"), "{e}");
    }
}
