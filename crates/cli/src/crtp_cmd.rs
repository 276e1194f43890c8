//! `streamline crtp ...`: offline tools over CRTP captures.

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
    let reader = PcapReader::new(&bytes[..])
        .with_context(|| format!("{} is not a CRTP capture", path.display()))?;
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
            json_line(&record, t - t0).to_string()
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
        Medium::Usb { serial } => format!("usb {}", String::from_utf8_lossy(serial)),
    }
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
        Value::Text(t) => format!("{t:?}"),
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
                Ok(d) => {
                    let fields: Vec<String> = d.fields.iter().map(value_text).collect();
                    format!("{head} {port} {} {}", d.kind, fields.join(" "))
                }
                Err(e) => format!("{head} {port} unknown [{}] ({e})", hex(&r.data)),
            }
        }
        Err(e) => format!("{head}  -:- invalid [{}] ({e})", hex(&r.data)),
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
            o.insert("usb_serial".into(), json!(String::from_utf8_lossy(serial)));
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
