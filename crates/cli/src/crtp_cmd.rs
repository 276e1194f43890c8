//! `streamline crtp ...`: offline tools over CRTP captures.
//!
//! Everything printed that comes from a capture (console text, names, USB serials) is escaped:
//! a crafted capture must not be able to move the cursor, retitle the terminal or reorder
//! text. Text output escapes control characters (C0, DEL, C1), bidirectional and zero-width
//! format characters and invalid UTF-8; JSON output escapes the same characters as `\uXXXX`,
//! which decodes to the same string.

use std::fmt::Write as _;
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use serde_json::{Map, Value as Json, json};
use streamline_crtp::decode::{Direction, describe};
use streamline_crtp::pcap::{Medium, PcapReader, PcapRecord};
use streamline_crtp::{Field, Packet, Value};

/// Decode every packet of a capture to stdout; returns the number of records.
pub fn decode(path: &Path, as_json: bool, out: &mut dyn Write) -> Result<usize> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    // PcapError already says "not a CRTP capture" where that is the reason: name the file only.
    let reader =
        PcapReader::new(&bytes[..]).with_context(|| format!("cannot decode {}", path.display()))?;
    let mut first: Option<f64> = None;
    let mut n = 0;
    for record in reader {
        let record = record.with_context(|| {
            format!(
                "{}: capture damaged after {n} records (the records before were printed)",
                path.display()
            )
        })?;
        let t = record.timestamp.as_secs_f64();
        let t0 = *first.get_or_insert(t);
        let line = if as_json {
            json_escape_controls(&json_line(&record, t - t0).to_string())
        } else {
            text_line(&record, t - t0)
        };
        writeln!(out, "{line}")?;
        n += 1;
    }
    Ok(n)
}

fn hex(bytes: &[u8]) -> String {
    let mut s = String::with_capacity(bytes.len() * 3);
    for (i, b) in bytes.iter().enumerate() {
        if i > 0 {
            s.push(' ');
        }
        let _ = write!(s, "{b:02x}");
    }
    s
}

fn medium_text(m: &Medium) -> String {
    match m {
        Medium::Radio { address, channel } => format!("{} ch{channel}", hex_compact(address)),
        Medium::Usb { serial } => format!("usb {}", escape_bytes(serial)),
    }
}

/// Characters a terminal may act on rather than show: C0 and C1 controls, DEL, and the
/// format characters that reorder or hide text (bidi embeddings, overrides and isolates,
/// zero-width marks, the byte-order mark).
fn is_unsafe_char(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{200B}'..='\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2060}'..='\u{206F}' | '\u{FEFF}')
}

/// `s` with every unsafe character as `\u{..}` (`\n`, `\r`, `\t` for those); in quotes
/// (`quoted`), `"` and `\` are escaped too so the value's end is unambiguous.
fn escape_str(s: &str, quoted: bool) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            '"' | '\\' if quoted => {
                out.push('\\');
                out.push(c);
            }
            c if is_unsafe_char(c) => {
                let _ = write!(out, "\\u{{{:x}}}", u32::from(c));
            }
            c => out.push(c),
        }
    }
    out
}

/// Bytes that should be text (a USB serial): valid UTF-8 as [`escape_str`], every other byte
/// as `\xNN`.
fn escape_bytes(bytes: &[u8]) -> String {
    escape_utf8_chunks(bytes, false)
}

/// [`escape_bytes`] for a value printed in quotes.
fn escape_bytes_quoted(bytes: &[u8]) -> String {
    escape_utf8_chunks(bytes, true)
}

fn escape_utf8_chunks(bytes: &[u8], quoted: bool) -> String {
    let mut out = String::new();
    for chunk in bytes.utf8_chunks() {
        out.push_str(&escape_str(chunk.valid(), quoted));
        for b in chunk.invalid() {
            let _ = write!(out, "\\x{b:02x}");
        }
    }
    out
}

/// A serialised JSON value with the unsafe characters serde_json leaves as they are (DEL, C1,
/// format characters; it already escapes C0) written as `\uXXXX`. They occur only inside
/// strings, where the escape decodes to the same character.
fn json_escape_controls(json: &str) -> String {
    if !json.chars().any(is_unsafe_char) {
        return json.to_string();
    }
    let mut out = String::with_capacity(json.len() + 16);
    for c in json.chars() {
        if is_unsafe_char(c) {
            let _ = write!(out, "\\u{:04x}", u32::from(c));
        } else {
            out.push(c);
        }
    }
    out
}

fn hex_compact(bytes: &[u8]) -> String {
    bytes.iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02X}");
        s
    })
}

fn dir_text(d: Direction) -> &'static str {
    match d {
        Direction::Uplink => "up",
        Direction::Downlink => "down",
    }
}

fn value_text(f: &Field) -> String {
    let v = match &f.value {
        Value::Float(x) => format!("{x:.6}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string(),
        Value::Int(i) => i.to_string(),
        Value::Bool(b) => b.to_string(),
        Value::Text(t) => format!("\"{}\"", escape_str(t, true)),
        Value::Bytes(b) => format!("[{}]", hex(b)),
    };
    match f.unit {
        Some(u) => format!("{}={v} {u}", f.name),
        None => format!("{}={v}", f.name),
    }
}

fn text_line(r: &PcapRecord, t: f64) -> String {
    let head = format!(
        "{t:10.6} {:<4} {}",
        dir_text(r.direction),
        medium_text(&r.medium)
    );
    match Packet::try_from(&r.data[..]) {
        Ok(p) => {
            let port = format!("{:>2}:{}", p.port(), p.channel());
            match describe(&p, r.direction) {
                // Console bytes need not be UTF-8 (and a character may be split across
                // packets): show the bytes that are not as `\xNN`, not as U+FFFD.
                Ok(d) if d.kind == "console" => {
                    format!(
                        "{head} {port} console text=\"{}\"",
                        escape_bytes_quoted(p.data())
                    )
                }
                Ok(d) => {
                    let fields: Vec<String> = d.fields.iter().map(value_text).collect();
                    format!("{head} {port} {} {}", d.kind, fields.join(" "))
                }
                Err(e) => format!(
                    "{head} {port} unknown [{}] ({})",
                    hex(&r.data),
                    escape_str(&e.to_string(), false)
                ),
            }
        }
        Err(e) => format!(
            "{head}  -:- invalid [{}] ({})",
            hex(&r.data),
            escape_str(&e.to_string(), false)
        ),
    }
}

fn field_json(f: &Field) -> Json {
    let v = match &f.value {
        Value::Float(x) if x.is_finite() => json!(x),
        Value::Float(x) => json!(x.to_string()),
        Value::Int(i) => json!(i),
        Value::Bool(b) => json!(b),
        Value::Text(t) => json!(t),
        Value::Bytes(b) => json!(hex(b)),
    };
    match f.unit {
        Some(u) => json!({ "name": f.name, "value": v, "unit": u }),
        None => json!({ "name": f.name, "value": v }),
    }
}

fn json_line(r: &PcapRecord, t: f64) -> Json {
    let mut o = Map::new();
    // Captures carry microseconds; print no more digits than that.
    o.insert("t_s".into(), json!((t * 1e6).round() / 1e6));
    o.insert(
        "direction".into(),
        json!(match r.direction {
            Direction::Uplink => "uplink",
            Direction::Downlink => "downlink",
        }),
    );
    match &r.medium {
        Medium::Radio { address, channel } => {
            o.insert("address".into(), json!(hex_compact(address)));
            o.insert("channel".into(), json!(channel));
        }
        Medium::Usb { serial } => {
            // A serial that is not UTF-8 keeps its bytes visible rather than U+FFFD.
            o.insert("usb_serial".into(), json!(escape_bytes(serial)));
        }
    }
    o.insert("device".into(), json!(r.device));
    o.insert("raw".into(), json!(hex(&r.data)));
    match Packet::try_from(&r.data[..]) {
        Ok(p) => {
            o.insert("port".into(), json!(p.port()));
            o.insert("crtp_channel".into(), json!(p.channel()));
            match describe(&p, r.direction) {
                Ok(d) => {
                    o.insert("kind".into(), json!(d.kind));
                    // A list, not a map: packed packets repeat field names per entry.
                    let fields: Vec<Json> = d.fields.iter().map(field_json).collect();
                    o.insert("fields".into(), Json::Array(fields));
                }
                Err(e) => {
                    o.insert("kind".into(), json!("unknown"));
                    o.insert("error".into(), json!(e.to_string()));
                }
            }
        }
        Err(e) => {
            o.insert("kind".into(), json!("invalid"));
            o.insert("error".into(), json!(e.to_string()));
        }
    }
    Json::Object(o)
}
