//! Caffe's two file formats, read without Caffe: the protobuf text format of a
//! `deploy.prototxt` (a small tokenizer and parser into a generic message tree) and the
//! binary protobuf of a `.caffemodel` / `.binaryproto` (hand-written prost messages
//! holding only the fields camal reads).
//!
//! Field numbers are those of BVLC Caffe's `src/caffe/proto/caffe.proto`:
//! `NetParameter { name = 1, layers = 2 (V1LayerParameter), layer = 100 }`,
//! `LayerParameter { name = 1, type = 2, blobs = 7 }`,
//! `V1LayerParameter { name = 4, type = 5 (enum), blobs = 6, layer = 1 (V0) }`,
//! `BlobProto { num = 1, channels = 2, height = 3, width = 4, data = 5 (packed float),
//! shape = 7, double_data = 8 }`, `BlobShape { dim = 1 (packed int64) }`. Fields not
//! listed are skipped by the decoder. prost accepts repeated numbers both packed and
//! unpacked, as protobuf requires.

use prost::bytes::Bytes;

/// `NetParameter`, with each layer kept as its undecoded bytes so that a reader can
/// decode only the layers it needs (the fully connected layers hold most of a model).
#[derive(Clone, PartialEq, prost::Message)]
pub struct NetIndex {
    #[prost(string, optional, tag = "1")]
    pub name: Option<String>,
    /// `repeated V1LayerParameter layers = 2` (deprecated form).
    #[prost(bytes = "bytes", repeated, tag = "2")]
    pub layers: Vec<Bytes>,
    /// `repeated LayerParameter layer = 100`.
    #[prost(bytes = "bytes", repeated, tag = "100")]
    pub layer: Vec<Bytes>,
}

/// The identifying fields of a `LayerParameter`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct LayerHead {
    #[prost(string, optional, tag = "1")]
    pub name: Option<String>,
    #[prost(string, optional, tag = "2")]
    pub r#type: Option<String>,
}

/// The identifying fields of a `V1LayerParameter`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct V1LayerHead {
    #[prost(string, optional, tag = "4")]
    pub name: Option<String>,
    #[prost(int32, optional, tag = "5")]
    pub r#type: Option<i32>,
    /// `optional V0LayerParameter layer = 1`: present only in pre-2014 models.
    #[prost(bytes = "bytes", optional, tag = "1")]
    pub v0: Option<Bytes>,
}

/// The parameter blobs of a `LayerParameter` (`repeated BlobProto blobs = 7`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct LayerBlobs {
    #[prost(message, repeated, tag = "7")]
    pub blobs: Vec<BlobProto>,
}

/// The parameter blobs of a `V1LayerParameter` (`repeated BlobProto blobs = 6`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct V1LayerBlobs {
    #[prost(message, repeated, tag = "6")]
    pub blobs: Vec<BlobProto>,
}

/// `BlobShape`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct BlobShape {
    #[prost(int64, repeated, tag = "1")]
    pub dim: Vec<i64>,
}

/// `BlobProto`: a tensor, with its shape either in `shape` or in the legacy 4-D fields
/// (int32 in BVLC Caffe, int64 in some forks: the same varints on the wire).
#[derive(Clone, PartialEq, prost::Message)]
pub struct BlobProto {
    #[prost(int64, optional, tag = "1")]
    pub num: Option<i64>,
    #[prost(int64, optional, tag = "2")]
    pub channels: Option<i64>,
    #[prost(int64, optional, tag = "3")]
    pub height: Option<i64>,
    #[prost(int64, optional, tag = "4")]
    pub width: Option<i64>,
    #[prost(float, repeated, tag = "5")]
    pub data: Vec<f32>,
    #[prost(message, optional, tag = "7")]
    pub shape: Option<BlobShape>,
    #[prost(double, repeated, tag = "8")]
    pub double_data: Vec<f64>,
}

impl BlobProto {
    /// The blob's shape: `shape.dim`, else the legacy `[num, channels, height, width]`.
    pub fn dims(&self) -> Result<Vec<usize>, String> {
        let dims: Vec<i64> = match &self.shape {
            Some(s) if !s.dim.is_empty() => s.dim.clone(),
            _ => [self.num, self.channels, self.height, self.width].iter().map(|d| d.unwrap_or(0)).collect(),
        };
        dims.iter()
            .map(|&d| usize::try_from(d).map_err(|_| format!("negative dimension in blob shape {dims:?}")))
            .collect()
    }

    /// The values as f32 (`data`, or `double_data` converted), checked against the shape.
    pub fn values(&self) -> Result<(Vec<usize>, Vec<f32>), String> {
        let dims = self.dims()?;
        let data = if self.data.is_empty() && !self.double_data.is_empty() {
            self.double_data.iter().map(|&v| v as f32).collect()
        } else {
            self.data.clone()
        };
        let count = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).unwrap_or(usize::MAX);
        if count != data.len() {
            return Err(format!("blob of shape {dims:?} holds {} values instead of {count}", data.len()));
        }
        Ok((dims, data))
    }
}

/// A value in a text-format message.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A quoted string (quotes removed, escapes resolved).
    Str(String),
    /// A bare word: a number, an enum name, true/false.
    Word(String),
    Msg(Message),
}

/// One `name: value` or `name { ... }` of a text-format message.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    pub name: String,
    pub value: Value,
    /// 1-based line of the field name.
    pub line: usize,
}

/// A text-format message: its fields in file order (repeated fields appear repeatedly).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Message {
    pub fields: Vec<Field>,
}

/// Reads a text-format message: returns `line N: what is wrong` on a syntax error.
pub fn parse_text(text: &str) -> Result<Message, String> {
    let tokens = tokenize(text)?;
    let mut p = Parser { tokens, at: 0 };
    let m = p.message(None)?;
    Ok(m)
}

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Word(String),
    Str(String),
    Punct(char),
}

fn tokenize(text: &str) -> Result<Vec<(Tok, usize)>, String> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let (mut i, mut line) = (0, 1);
    while i < b.len() {
        let c = b[i];
        match c {
            b'\n' => {
                line += 1;
                i += 1;
            }
            c if c.is_ascii_whitespace() => i += 1,
            b'#' => {
                while i < b.len() && b[i] != b'\n' {
                    i += 1;
                }
            }
            b'{' | b'}' | b'<' | b'>' | b':' | b',' | b';' | b'[' | b']' => {
                out.push((Tok::Punct(c as char), line));
                i += 1;
            }
            b'"' | b'\'' => {
                let start_line = line;
                let (s, next) = string_literal(b, i)
                    .ok_or_else(|| format!("line {start_line}: unterminated or malformed string"))?;
                out.push((Tok::Str(s), start_line));
                i = next;
            }
            c if c.is_ascii_alphanumeric() || matches!(c, b'_' | b'-' | b'+' | b'.') => {
                let s = i;
                while i < b.len() && (b[i].is_ascii_alphanumeric() || matches!(b[i], b'_' | b'-' | b'+' | b'.')) {
                    i += 1;
                }
                out.push((Tok::Word(text[s..i].to_string()), line));
            }
            _ => {
                let ch = text[i..].chars().next().unwrap_or('?');
                return Err(format!("line {line}: unexpected character {ch:?}"));
            }
        }
    }
    Ok(out)
}

/// A quoted string starting at `b[i]`; returns its value and the index after it.
fn string_literal(b: &[u8], i: usize) -> Option<(String, usize)> {
    let q = b[i];
    let mut j = i + 1;
    let mut bytes = Vec::new();
    while j < b.len() {
        match b[j] {
            c if c == q => return Some((String::from_utf8_lossy(&bytes).into_owned(), j + 1)),
            b'\n' => return None,
            b'\\' => {
                let e = *b.get(j + 1)?;
                j += 2;
                match e {
                    b'n' => bytes.push(b'\n'),
                    b't' => bytes.push(b'\t'),
                    b'r' => bytes.push(b'\r'),
                    b'x' | b'X' => {
                        let mut v = 0u32;
                        let mut n = 0;
                        while n < 2 && j < b.len() && b[j].is_ascii_hexdigit() {
                            v = v * 16 + (b[j] as char).to_digit(16)?;
                            j += 1;
                            n += 1;
                        }
                        bytes.push(v as u8);
                    }
                    b'0'..=b'7' => {
                        let mut v = (e - b'0') as u32;
                        let mut n = 1;
                        while n < 3 && j < b.len() && (b'0'..=b'7').contains(&b[j]) {
                            v = v * 8 + (b[j] - b'0') as u32;
                            j += 1;
                            n += 1;
                        }
                        bytes.push(v as u8);
                    }
                    other => bytes.push(other),
                }
            }
            c => {
                bytes.push(c);
                j += 1;
            }
        }
    }
    None
}

struct Parser {
    tokens: Vec<(Tok, usize)>,
    at: usize,
}

impl Parser {
    fn peek(&self) -> Option<&Tok> {
        self.tokens.get(self.at).map(|t| &t.0)
    }

    fn line(&self) -> usize {
        self.tokens.get(self.at).or(self.tokens.last()).map(|t| t.1).unwrap_or(1)
    }

    fn eat(&mut self, c: char) -> bool {
        if self.peek() == Some(&Tok::Punct(c)) {
            self.at += 1;
            true
        } else {
            false
        }
    }

    /// Fields until `close` (or the end of the input when None).
    fn message(&mut self, close: Option<char>) -> Result<Message, String> {
        let mut m = Message::default();
        loop {
            let line = self.line();
            match self.peek().cloned() {
                None => {
                    return match close {
                        None => Ok(m),
                        Some(c) => Err(format!("line {line}: missing {c:?} at the end of the file")),
                    }
                }
                Some(Tok::Punct(c)) if Some(c) == close => {
                    self.at += 1;
                    return Ok(m);
                }
                Some(Tok::Punct(',' | ';')) => self.at += 1,
                Some(Tok::Word(name)) => {
                    self.at += 1;
                    self.field(&mut m, name, line)?;
                }
                Some(t) => return Err(format!("line {line}: expected a field name, found {}", show(&t))),
            }
        }
    }

    fn field(&mut self, m: &mut Message, name: String, line: usize) -> Result<(), String> {
        let colon = self.eat(':');
        if let Some(close) = self.open() {
            let sub = self.message(Some(close))?;
            m.fields.push(Field { name, value: Value::Msg(sub), line });
            return Ok(());
        }
        if !colon {
            return Err(format!("line {line}: expected ':' or '{{' after {name:?}"));
        }
        if self.eat('[') {
            // `name: [v1, v2, ...]`: one field per element.
            if self.eat(']') {
                return Ok(());
            }
            loop {
                let l = self.line();
                let value = match self.open() {
                    Some(close) => Value::Msg(self.message(Some(close))?),
                    None => self.scalar(&name)?,
                };
                m.fields.push(Field { name: name.clone(), value, line: l });
                if self.eat(']') {
                    return Ok(());
                }
                if !self.eat(',') {
                    return Err(format!("line {}: expected ',' or ']' in the list of {name:?}", self.line()));
                }
            }
        }
        let value = self.scalar(&name)?;
        m.fields.push(Field { name, value, line });
        Ok(())
    }

    /// Consumes `{` or `<` and returns the matching closer.
    fn open(&mut self) -> Option<char> {
        if self.eat('{') {
            Some('}')
        } else if self.eat('<') {
            Some('>')
        } else {
            None
        }
    }

    fn scalar(&mut self, name: &str) -> Result<Value, String> {
        let line = self.line();
        match self.peek().cloned() {
            Some(Tok::Word(w)) => {
                self.at += 1;
                Ok(Value::Word(w))
            }
            Some(Tok::Str(s)) => {
                self.at += 1;
                // Adjacent strings concatenate.
                let mut s = s;
                while let Some(Tok::Str(t)) = self.peek().cloned() {
                    self.at += 1;
                    s.push_str(&t);
                }
                Ok(Value::Str(s))
            }
            Some(t) => Err(format!("line {line}: expected a value for {name:?}, found {}", show(&t))),
            None => Err(format!("line {line}: expected a value for {name:?} at the end of the file")),
        }
    }
}

fn show(t: &Tok) -> String {
    match t {
        Tok::Word(w) => format!("{w:?}"),
        Tok::Str(s) => format!("the string {s:?}"),
        Tok::Punct(c) => format!("{c:?}"),
    }
}

impl Message {
    /// Every field called `name`, in order.
    pub fn all<'a>(&'a self, name: &'a str) -> impl Iterator<Item = &'a Field> + 'a {
        self.fields.iter().filter(move |f| f.name == name)
    }

    /// The last field called `name` (protobuf: the last value of a singular field wins).
    pub fn get(&self, name: &str) -> Option<&Field> {
        self.fields.iter().rev().find(|f| f.name == name)
    }

    /// The sub-messages called `name`.
    pub fn messages<'a>(&'a self, name: &'a str) -> impl Iterator<Item = &'a Message> + 'a {
        self.all(name).filter_map(|f| match &f.value {
            Value::Msg(m) => Some(m),
            _ => None,
        })
    }

    /// The (last) sub-message called `name`, or an empty one.
    pub fn message(&self, name: &str) -> Message {
        self.messages(name).last().cloned().unwrap_or_default()
    }

    /// A string field (quoted; a bare word is accepted too).
    pub fn string(&self, name: &str) -> Result<Option<String>, String> {
        self.get(name).map(|f| f.text().map(str::to_string)).transpose()
    }

    /// Every value of a repeated string field.
    pub fn strings(&self, name: &str) -> Result<Vec<String>, String> {
        self.all(name).map(|f| f.text().map(str::to_string)).collect()
    }

    /// An unsigned integer field.
    pub fn uint(&self, name: &str) -> Result<Option<u64>, String> {
        self.get(name).map(Field::uint).transpose()
    }

    /// Every value of a repeated unsigned integer field.
    pub fn uints(&self, name: &str) -> Result<Vec<u64>, String> {
        self.all(name).map(Field::uint).collect()
    }

    /// A signed integer field.
    pub fn int(&self, name: &str) -> Result<Option<i64>, String> {
        self.get(name).map(Field::int).transpose()
    }

    /// Every value of a repeated signed integer field.
    pub fn ints(&self, name: &str) -> Result<Vec<i64>, String> {
        self.all(name).map(Field::int).collect()
    }

    /// A floating-point field.
    pub fn float(&self, name: &str) -> Result<Option<f64>, String> {
        self.get(name).map(Field::float).transpose()
    }

    /// Every value of a repeated floating-point field.
    pub fn floats(&self, name: &str) -> Result<Vec<f64>, String> {
        self.all(name).map(Field::float).collect()
    }

    /// A boolean field (`true`/`false`/`1`/`0`, any case for the words).
    pub fn boolean(&self, name: &str) -> Result<Option<bool>, String> {
        self.get(name)
            .map(|f| match f.word()?.to_ascii_lowercase().as_str() {
                "true" | "t" | "1" => Ok(true),
                "false" | "f" | "0" => Ok(false),
                w => Err(f.bad(&format!("expected true or false, found {w:?}"))),
            })
            .transpose()
    }

    /// An enum field: its value name (upper case) or number, as written.
    pub fn enumeration(&self, name: &str) -> Result<Option<String>, String> {
        self.get(name).map(|f| f.word().map(str::to_string)).transpose()
    }
}

impl Field {
    /// `line N: NAME: what`.
    pub fn bad(&self, what: &str) -> String {
        format!("line {}: {}: {what}", self.line, self.name)
    }

    fn text(&self) -> Result<&str, String> {
        match &self.value {
            Value::Str(s) | Value::Word(s) => Ok(s),
            Value::Msg(_) => Err(self.bad("expected a value, found a message")),
        }
    }

    fn word(&self) -> Result<&str, String> {
        match &self.value {
            Value::Word(s) => Ok(s),
            Value::Str(s) => Err(self.bad(&format!("expected a number or name, found the string {s:?}"))),
            Value::Msg(_) => Err(self.bad("expected a value, found a message")),
        }
    }

    fn uint(&self) -> Result<u64, String> {
        let w = self.word()?;
        parse_int(w)
            .and_then(|v| u64::try_from(v).ok())
            .ok_or_else(|| self.bad(&format!("expected an unsigned integer, found {w:?}")))
    }

    fn int(&self) -> Result<i64, String> {
        let w = self.word()?;
        parse_int(w).ok_or_else(|| self.bad(&format!("expected an integer, found {w:?}")))
    }

    fn float(&self) -> Result<f64, String> {
        let w = self.word()?;
        let number = |t: &str| match t.to_ascii_lowercase().as_str() {
            "inf" | "infinity" | "+inf" | "+infinity" => Some(f64::INFINITY),
            "-inf" | "-infinity" => Some(f64::NEG_INFINITY),
            "nan" => Some(f64::NAN),
            _ => t.parse::<f64>().ok().or_else(|| parse_int(t).map(|v| v as f64)),
        };
        // `1.5f` is accepted by protobuf's text parser.
        let v = number(w).or_else(|| w.strip_suffix(['f', 'F']).and_then(number));
        v.ok_or_else(|| self.bad(&format!("expected a number, found {w:?}")))
    }
}

/// Decimal, hex (`0x..`) or octal (`0..`) integers, with an optional sign.
fn parse_int(w: &str) -> Option<i64> {
    let (neg, digits) = match w.strip_prefix('-') {
        Some(d) => (true, d),
        None => (false, w.strip_prefix('+').unwrap_or(w)),
    };
    let v = if let Some(h) = digits.strip_prefix("0x").or_else(|| digits.strip_prefix("0X")) {
        i64::from_str_radix(h, 16).ok()?
    } else if digits.len() > 1 && digits.starts_with('0') && digits.bytes().all(|c| c.is_ascii_digit()) {
        i64::from_str_radix(&digits[1..], 8).ok()?
    } else {
        digits.parse::<i64>().ok()?
    };
    Some(if neg { -v } else { v })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_messages_lists_strings_and_comments() {
        let m = parse_text(
            "name: \"a\" 'b' # comment\nlayer { type: \"Conv\" p { k: 3 k: 5 } }\nlayer < x: [1, 2, 0x10] >\ninput_dim: 10;\nr: 1e-4 s: -inf",
        )
        .unwrap();
        assert_eq!(m.string("name").unwrap().unwrap(), "ab");
        let layers: Vec<_> = m.messages("layer").collect();
        assert_eq!(layers.len(), 2);
        assert_eq!(layers[0].message("p").uints("k").unwrap(), vec![3, 5]);
        assert_eq!(layers[1].uints("x").unwrap(), vec![1, 2, 16]);
        assert_eq!(m.uint("input_dim").unwrap(), Some(10));
        assert_eq!(m.float("r").unwrap(), Some(1e-4));
        assert_eq!(m.float("s").unwrap(), Some(f64::NEG_INFINITY));
    }

    #[test]
    fn syntax_errors_name_the_line() {
        let e = parse_text("layer {\n  name: \"x\"\n  type \"Conv\"\n}").unwrap_err();
        assert!(e.starts_with("line 3:"), "{e}");
        let e = parse_text("layer {\n  name: \"x\"\n").unwrap_err();
        assert!(e.contains("missing '}'"), "{e}");
        let e = parse_text("a: \"unterminated\n").unwrap_err();
        assert!(e.contains("line 1"), "{e}");
        let m = parse_text("k: abc").unwrap();
        assert!(m.uint("k").unwrap_err().contains("line 1: k: expected an unsigned integer"));
    }
}
