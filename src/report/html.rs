//! `report.html`: the whole experiment report in one self-contained page a browser opens offline:
//! inline CSS, the tables of [`super::tables`], and every figure as inline SVG (no `src` or `href`
//! pointing anywhere).

use std::fmt::Write as _;

use crate::Result;
use crate::error::Error;
use crate::report::experiment::Report;
use crate::report::figures::Figure;
use crate::report::tables::{self, Grid};

const STYLE: &str = "body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#202020}\
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}\
th,td{border:1px solid #ccc;padding:0.3em 0.6em;text-align:right}\
th:first-child,td:first-child{text-align:left}\
th{background:#f0f0f0}\
figure{margin:2em 0}figure svg{max-width:100%;height:auto}\
figcaption{font-size:0.9em;color:#555}";

/// Escapes text for HTML content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

fn grid(g: &Grid) -> String {
    let mut out = String::from("<table>\n<tr>");
    for h in &g.header {
        write!(out, "<th>{}</th>", escape(h)).expect("writing to a string");
    }
    out.push_str("</tr>\n");
    for row in &g.rows {
        out.push_str("<tr>");
        for c in row {
            write!(out, "<td>{}</td>", escape(c)).expect("writing to a string");
        }
        out.push_str("</tr>\n");
    }
    out.push_str("</table>\n");
    out
}

/// The SVG of `figure`, as it goes inline: its file without an XML declaration.
fn inline_svg(figure: &Figure) -> Result<String> {
    let text = std::fs::read_to_string(&figure.svg).map_err(|e| Error::io("reading", &figure.svg, e))?;
    let start = text.find("<svg").ok_or_else(|| Error::Input(format!("{}: no <svg> element", figure.svg.display())))?;
    Ok(text[start..].trim_end().to_string())
}

/// The page: protocol, tables, notes, then the figures of each section (`(title, figures)`).
pub fn page(report: &Report, sections: &[(&str, &[Figure])]) -> Result<String> {
    let mut out = String::from("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    write!(out, "<title>Experiment report</title>\n<style>{STYLE}</style>\n</head>\n<body>\n").expect("writing");
    out.push_str("<h1>Experiment report</h1>\n<h2>Protocol</h2>\n");
    writeln!(out, "<p>{}</p>", escape(&tables::protocol(report))).expect("writing to a string");
    write!(out, "<h2>{}</h2>\n{}", escape(tables::TABLE1_TITLE), grid(&tables::table1(report))).expect("writing");
    write!(out, "<h2>{}</h2>\n{}", escape(tables::IQM_TITLE), grid(&tables::iqm_table(report))).expect("writing");
    writeln!(out, "<h2>{}</h2>", escape(tables::POI_TITLE)).expect("writing to a string");
    if report.improvements.is_empty() {
        writeln!(out, "<p>{}</p>", escape(tables::NO_POI)).expect("writing to a string");
    } else {
        out.push_str(&grid(&tables::poi_table(report)));
    }
    let notes = tables::notes(report);
    if !notes.is_empty() {
        out.push_str("<h2>Notes</h2>\n<ul>\n");
        for n in notes {
            writeln!(out, "<li>{}</li>", escape(&n)).expect("writing to a string");
        }
        out.push_str("</ul>\n");
    }
    for (title, figures) in sections.iter().filter(|(_, f)| !f.is_empty()) {
        writeln!(out, "<h2>{}</h2>", escape(title)).expect("writing to a string");
        for f in *figures {
            let caption = escape(&f.caption);
            writeln!(out, "<figure>\n{}\n<figcaption>{caption}</figcaption>\n</figure>", inline_svg(f)?)
                .expect("writing to a string");
        }
    }
    out.push_str("</body>\n</html>\n");
    Ok(out)
}
