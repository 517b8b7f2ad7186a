//! A STEP (ISO 10303-21) reader: tokenizes the DATA section into entity instances
//! `#id = TYPE(args);` with typed values, so the IFC layer can look attributes up by index.
//! Every malformed input is a [`StepError`] with the byte offset and line, never a panic.

use std::collections::HashMap;

/// A STEP text could not be parsed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("STEP line {line} (byte {offset}): {message}")]
pub struct StepError {
    /// 1-based line of the problem.
    pub line: usize,
    /// Byte offset of the problem.
    pub offset: usize,
    /// What was wrong.
    pub message: String,
}

/// One attribute value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `$`: not given.
    Null,
    /// `*`: derived.
    Derived,
    /// `#12`.
    Ref(u64),
    /// An integer.
    Int(i64),
    /// A real.
    Real(f64),
    /// A decoded string.
    Str(String),
    /// `.ENUM.` (without dots, upper case as written).
    Enum(String),
    /// `( … )`.
    List(Vec<Value>),
    /// `IFCLENGTHMEASURE(2.0)`: a typed value (select).
    Typed(String, Box<Value>),
}

impl Value {
    /// The entity reference, if this is one.
    pub fn as_ref_id(&self) -> Option<u64> {
        match self {
            Value::Ref(r) => Some(*r),
            _ => None,
        }
    }
    /// A number (integers widen, typed values unwrap).
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Real(v) => Some(*v),
            Value::Int(v) => Some(*v as f64),
            Value::Typed(_, v) => v.as_f64(),
            _ => None,
        }
    }
    /// A string (typed labels unwrap).
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            Value::Typed(_, v) => v.as_str(),
            _ => None,
        }
    }
    /// An enumeration value.
    pub fn as_enum(&self) -> Option<&str> {
        match self {
            Value::Enum(s) => Some(s),
            _ => None,
        }
    }
    /// A list (empty for anything else).
    pub fn as_list(&self) -> &[Value] {
        match self {
            Value::List(v) => v,
            _ => &[],
        }
    }
}

/// One entity instance.
#[derive(Debug, Clone, PartialEq)]
pub struct Entity {
    /// Its type name in upper case (`IFCWALL`).
    pub type_name: String,
    /// Attributes in schema order.
    pub args: Vec<Value>,
}

impl Entity {
    /// Attribute `i`, `Null` when absent.
    pub fn arg(&self, i: usize) -> &Value {
        const NULL: Value = Value::Null;
        self.args.get(i).unwrap_or(&NULL)
    }
}

/// A parsed STEP file: header schema and the instances of the DATA section.
#[derive(Debug, Clone)]
pub struct StepFile {
    /// `FILE_SCHEMA` identifiers in upper case, e.g. `IFC2X3`, `IFC4`.
    pub schema: Vec<String>,
    /// Instances by id.
    pub entities: HashMap<u64, Entity>,
    /// Byte offset where the DATA section's closing `ENDSEC;` starts (for appending).
    pub data_end: usize,
    /// Highest instance id.
    pub max_id: u64,
}

impl StepFile {
    /// The instance `#id`.
    pub fn get(&self, id: u64) -> Option<&Entity> {
        self.entities.get(&id)
    }
}

struct Lexer<'a> {
    s: &'a [u8],
    pos: usize,
}

impl<'a> Lexer<'a> {
    fn err(&self, message: impl Into<String>) -> StepError {
        let upto = self.pos.min(self.s.len());
        StepError {
            line: 1 + self.s[..upto].iter().filter(|&&b| b == b'\n').count(),
            offset: upto,
            message: message.into(),
        }
    }

    fn skip_ws(&mut self) -> Result<(), StepError> {
        loop {
            match self.s.get(self.pos) {
                Some(b) if b.is_ascii_whitespace() => self.pos += 1,
                Some(b'/') if self.s.get(self.pos + 1) == Some(&b'*') => {
                    let start = self.pos;
                    self.pos += 2;
                    loop {
                        match self.s.get(self.pos) {
                            None => {
                                self.pos = start;
                                return Err(self.err("unterminated comment"));
                            }
                            Some(b'*') if self.s.get(self.pos + 1) == Some(&b'/') => {
                                self.pos += 2;
                                break;
                            }
                            _ => self.pos += 1,
                        }
                    }
                }
                _ => return Ok(()),
            }
        }
    }

    fn peek(&mut self) -> Result<Option<u8>, StepError> {
        self.skip_ws()?;
        Ok(self.s.get(self.pos).copied())
    }

    fn expect(&mut self, b: u8) -> Result<(), StepError> {
        match self.peek()? {
            Some(c) if c == b => {
                self.pos += 1;
                Ok(())
            }
            Some(c) => Err(self.err(format!("expected `{}`, found `{}`", b as char, c as char))),
            None => Err(self.err(format!("expected `{}`, found end of file", b as char))),
        }
    }

    fn keyword(&mut self) -> Result<String, StepError> {
        self.skip_ws()?;
        let start = self.pos;
        while let Some(&b) = self.s.get(self.pos) {
            if b.is_ascii_alphanumeric() || b == b'_' || b == b'-' {
                self.pos += 1;
            } else {
                break;
            }
        }
        if start == self.pos {
            return Err(self.err("expected a keyword"));
        }
        Ok(String::from_utf8_lossy(&self.s[start..self.pos]).to_ascii_uppercase())
    }

    fn number(&mut self) -> Result<Value, StepError> {
        let start = self.pos;
        if matches!(self.s.get(self.pos), Some(b'-') | Some(b'+')) {
            self.pos += 1;
        }
        let mut real = false;
        while let Some(&b) = self.s.get(self.pos) {
            match b {
                b'0'..=b'9' => self.pos += 1,
                b'.' | b'E' | b'e' => {
                    real = true;
                    self.pos += 1;
                }
                b'-' | b'+' if matches!(self.s[self.pos - 1], b'E' | b'e') => self.pos += 1,
                _ => break,
            }
        }
        let text = std::str::from_utf8(&self.s[start..self.pos]).unwrap_or("");
        let bad = |lx: &Self| lx.err(format!("malformed number `{text}`"));
        if real {
            // STEP allows `1.` and `1.E3`; Rust parses both.
            text.parse::<f64>().map(Value::Real).map_err(|_| bad(self))
        } else {
            text.parse::<i64>().map(Value::Int).map_err(|_| bad(self))
        }
    }

    fn string(&mut self) -> Result<Value, StepError> {
        let start = self.pos;
        self.pos += 1;
        let mut raw = Vec::new();
        loop {
            match self.s.get(self.pos) {
                None => {
                    self.pos = start;
                    return Err(self.err("unterminated string"));
                }
                Some(b'\'') if self.s.get(self.pos + 1) == Some(&b'\'') => {
                    raw.push(b'\'');
                    self.pos += 2;
                }
                Some(b'\'') => {
                    self.pos += 1;
                    break;
                }
                Some(&b) => {
                    raw.push(b);
                    self.pos += 1;
                }
            }
        }
        decode_string(&raw).map(Value::Str).map_err(|m| {
            self.pos = start;
            self.err(m)
        })
    }

    fn value(&mut self) -> Result<Value, StepError> {
        match self.peek()? {
            None => Err(self.err("expected a value, found end of file")),
            Some(b'$') => {
                self.pos += 1;
                Ok(Value::Null)
            }
            Some(b'*') => {
                self.pos += 1;
                Ok(Value::Derived)
            }
            Some(b'#') => {
                self.pos += 1;
                let start = self.pos;
                while matches!(self.s.get(self.pos), Some(b'0'..=b'9')) {
                    self.pos += 1;
                }
                std::str::from_utf8(&self.s[start..self.pos])
                    .ok()
                    .and_then(|t| t.parse().ok())
                    .map(Value::Ref)
                    .ok_or_else(|| self.err("malformed reference"))
            }
            Some(b'\'') => self.string(),
            Some(b'"') => {
                // Binary: kept as a string of hex digits.
                self.pos += 1;
                let start = self.pos;
                while matches!(self.s.get(self.pos), Some(b) if b.is_ascii_hexdigit()) {
                    self.pos += 1;
                }
                let text = String::from_utf8_lossy(&self.s[start..self.pos]).into_owned();
                self.expect(b'"')?;
                Ok(Value::Str(text))
            }
            Some(b'.') => {
                self.pos += 1;
                let name = self.keyword()?;
                self.expect(b'.')?;
                Ok(Value::Enum(name))
            }
            Some(b'(') => self.list(),
            Some(b'-' | b'+' | b'0'..=b'9') => self.number(),
            Some(b) if b.is_ascii_alphabetic() => {
                let name = self.keyword()?;
                self.expect(b'(')?;
                let inner = self.value()?;
                self.expect(b')')?;
                Ok(Value::Typed(name, Box::new(inner)))
            }
            Some(b) => Err(self.err(format!("unexpected `{}`", b as char))),
        }
    }

    fn list(&mut self) -> Result<Value, StepError> {
        self.expect(b'(')?;
        let mut items = Vec::new();
        if self.peek()? == Some(b')') {
            self.pos += 1;
            return Ok(Value::List(items));
        }
        loop {
            items.push(self.value()?);
            match self.peek()? {
                Some(b',') => self.pos += 1,
                Some(b')') => {
                    self.pos += 1;
                    return Ok(Value::List(items));
                }
                _ => return Err(self.err("expected `,` or `)` in a list")),
            }
        }
    }
}

/// Decodes STEP string escapes: `\X2\…\X0\` (UTF-16), `\X4\…\X0\`, `\X\hh`, `\S\c`, `\\`.
fn decode_string(raw: &[u8]) -> Result<String, String> {
    let mut out = String::new();
    let mut i = 0;
    let hex = |bytes: &[u8]| -> Result<u32, String> {
        std::str::from_utf8(bytes)
            .ok()
            .and_then(|t| u32::from_str_radix(t, 16).ok())
            .ok_or_else(|| "malformed hex escape in string".to_string())
    };
    while i < raw.len() {
        if raw[i] == b'\\' {
            let rest = &raw[i..];
            if rest.starts_with(b"\\\\") {
                out.push('\\');
                i += 2;
            } else if rest.starts_with(b"\\X2\\") || rest.starts_with(b"\\X4\\") {
                let width = if rest[2] == b'2' { 4 } else { 8 };
                let end = find(rest, b"\\X0\\").ok_or("unterminated \\X2\\ escape")?;
                let body = &rest[4..end];
                if !body.len().is_multiple_of(width) {
                    return Err("malformed \\X2\\ escape".into());
                }
                let units: Vec<u32> = body.chunks(width).map(hex).collect::<Result<_, _>>()?;
                if width == 4 {
                    let u16s: Vec<u16> = units.iter().map(|&u| u as u16).collect();
                    out.push_str(&String::from_utf16_lossy(&u16s));
                } else {
                    out.extend(
                        units
                            .iter()
                            .map(|&u| char::from_u32(u).unwrap_or('\u{fffd}')),
                    );
                }
                i += end + 4;
            } else if rest.starts_with(b"\\X\\") && rest.len() >= 5 {
                let code = hex(&rest[3..5])?;
                out.push(char::from_u32(code).unwrap_or('\u{fffd}'));
                i += 5;
            } else if rest.starts_with(b"\\S\\") && rest.len() >= 4 {
                out.push(char::from_u32(rest[3] as u32 + 128).unwrap_or('\u{fffd}'));
                i += 4;
            } else if rest.starts_with(b"\\P") && rest.len() >= 4 && rest[3] == b'\\' {
                i += 4; // code page switch: ignored
            } else {
                out.push('\\');
                i += 1;
            }
        } else {
            // Plain bytes: STEP is ASCII, but tolerate UTF-8 written directly.
            let start = i;
            while i < raw.len() && raw[i] != b'\\' {
                i += 1;
            }
            out.push_str(&String::from_utf8_lossy(&raw[start..i]));
        }
    }
    Ok(out)
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Encodes text as a STEP string literal (quotes included; non-ASCII as `\X2\`).
pub fn encode_string(s: &str) -> String {
    let mut out = String::from("'");
    for c in s.chars() {
        match c {
            '\'' => out.push_str("''"),
            '\\' => out.push_str("\\\\"),
            ' '..='~' => out.push(c),
            _ => {
                out.push_str("\\X2\\");
                let mut buf = [0u16; 2];
                for u in c.encode_utf16(&mut buf) {
                    out.push_str(&format!("{u:04X}"));
                }
                out.push_str("\\X0\\");
            }
        }
    }
    out.push('\'');
    out
}

/// Parses a whole STEP file.
pub fn parse(text: &[u8]) -> Result<StepFile, StepError> {
    let mut lx = Lexer { s: text, pos: 0 };
    let magic = lx.keyword()?;
    if magic != "ISO-10303-21" {
        return Err(lx.err("not a STEP file: expected `ISO-10303-21;`"));
    }
    lx.expect(b';')?;
    let mut schema = Vec::new();
    let mut entities = HashMap::new();
    let mut data_end = None;
    let mut max_id = 0;
    loop {
        if lx.peek()?.is_none() {
            break;
        }
        let kw = lx.keyword()?;
        match kw.as_str() {
            "HEADER" => {
                lx.expect(b';')?;
                loop {
                    let name = lx.keyword()?;
                    if name == "ENDSEC" {
                        lx.expect(b';')?;
                        break;
                    }
                    let args = lx.list()?;
                    lx.expect(b';')?;
                    if name == "FILE_SCHEMA" {
                        for v in args.as_list().iter().flat_map(|v| v.as_list()) {
                            if let Some(s) = v.as_str() {
                                schema.push(s.to_ascii_uppercase());
                            }
                        }
                    }
                }
            }
            "DATA" => {
                if lx.peek()? == Some(b'(') {
                    lx.list()?;
                }
                lx.expect(b';')?;
                loop {
                    match lx.peek()? {
                        Some(b'#') => {}
                        Some(_) => {
                            let at = lx.pos;
                            let end = lx.keyword()?;
                            if end != "ENDSEC" {
                                return Err(
                                    lx.err(format!("expected `#id=` or ENDSEC, found {end}"))
                                );
                            }
                            lx.expect(b';')?;
                            data_end = Some(at);
                            break;
                        }
                        None => return Err(lx.err("DATA section not closed by ENDSEC;")),
                    }
                    let id = match lx.value()? {
                        Value::Ref(id) => id,
                        _ => return Err(lx.err("expected an instance id")),
                    };
                    lx.expect(b'=')?;
                    let type_name = lx.keyword()?;
                    let args = match lx.list()? {
                        Value::List(a) => a,
                        _ => Vec::new(),
                    };
                    lx.expect(b';')?;
                    if entities.insert(id, Entity { type_name, args }).is_some() {
                        return Err(lx.err(format!("instance #{id} defined twice")));
                    }
                    max_id = max_id.max(id);
                }
            }
            "END-ISO-10303-21" => {
                lx.expect(b';')?;
                break;
            }
            other => return Err(lx.err(format!("unexpected section `{other}`"))),
        }
    }
    let data_end = data_end.ok_or_else(|| lx.err("no DATA section"))?;
    Ok(StepFile {
        schema,
        entities,
        data_end,
        max_id,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_entities_and_values() {
        let text = b"ISO-10303-21;\nHEADER;FILE_SCHEMA(('IFC4'));ENDSEC;\nDATA;\n/* c */#1=IFCCARTESIANPOINT((0.,1.5E3,-2));\n#2=IFCWALL('a''b',$,*,.T.,(#1,#3),IFCLABEL('x'),'\\X2\\00E9\\X0\\');\nENDSEC;\nEND-ISO-10303-21;\n";
        let f = parse(text).unwrap();
        assert_eq!(f.schema, vec!["IFC4"]);
        assert_eq!(f.max_id, 2);
        let p = f.get(1).unwrap();
        let xs: Vec<f64> = p
            .arg(0)
            .as_list()
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        assert_eq!(xs, vec![0.0, 1500.0, -2.0]);
        let w = f.get(2).unwrap();
        assert_eq!(w.arg(0).as_str(), Some("a'b"));
        assert_eq!(w.arg(1), &Value::Null);
        assert_eq!(w.arg(3).as_enum(), Some("T"));
        assert_eq!(w.arg(5).as_str(), Some("x"));
        assert_eq!(w.arg(6).as_str(), Some("é"));
        assert_eq!(&text[f.data_end..f.data_end + 6], b"ENDSEC");
    }

    #[test]
    fn string_round_trip() {
        let s = "Beton C30/37 — 'ü' \\";
        let enc = encode_string(s);
        let f = parse(format!("ISO-10303-21;HEADER;ENDSEC;DATA;#1=X({enc});ENDSEC;").as_bytes())
            .unwrap();
        assert_eq!(f.get(1).unwrap().arg(0).as_str(), Some(s));
    }

    #[test]
    fn truncation_is_an_error() {
        let e = parse(b"ISO-10303-21;HEADER;ENDSEC;DATA;#1=X((1,2").unwrap_err();
        assert!(e.message.contains("expected"), "{e}");
    }
}
