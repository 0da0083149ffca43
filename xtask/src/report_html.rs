//! `report --html`: `index.html`, one self-contained page (no network, no
//! external scripts): the tables of `table.md`, the figures as inline SVG,
//! and an episode viewer that replays a trajectory over its final map
//! (a canvas and a slider). Opened as `index.html#selftest`, the page
//! replays its first episode from the first step to the last and writes
//! what it drew into `<pre id="selftest">`, for the headless-browser test.

use std::path::Path;

use anyhow::{Context, Result};
use serde_json::json;

use crate::report_data::Group;
use crate::report_plot::trajectory_panels;

/// `&`, `<`, `>` and `"` as entities.
fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Inline markdown of the tables: `code` spans, the rest escaped.
fn inline(s: &str) -> String {
    let mut out = String::new();
    for (i, part) in escape(s).split('`').enumerate() {
        if i % 2 == 1 {
            out += &format!("<code>{part}</code>");
        } else {
            out += part;
        }
    }
    out
}

/// The pipe tables and paragraphs of `table.md` as HTML.
pub(crate) fn markdown(md: &str) -> String {
    let mut html = String::new();
    let mut in_table = false;
    let mut header = true;
    for line in md.lines() {
        let l = line.trim();
        if l.starts_with('|') {
            let cells: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            if cells
                .iter()
                .all(|c| !c.is_empty() && c.chars().all(|ch| ch == '-' || ch == ':'))
            {
                continue;
            }
            if !in_table {
                html += "<table>\n";
                in_table = true;
                header = true;
            }
            let tag = if header { "th" } else { "td" };
            html += "<tr>";
            for c in cells {
                html += &format!("<{tag}>{}</{tag}>", inline(c));
            }
            html += "</tr>\n";
            header = false;
            continue;
        }
        if in_table {
            html += "</table>\n";
            in_table = false;
        }
        if !l.is_empty() {
            html += &format!("<p>{}</p>\n", inline(l));
        }
    }
    if in_table {
        html += "</table>\n";
    }
    html
}

/// The episodes the viewer offers: per group, those of its trajectory
/// figure (`per_group`, from different scenes first).
fn viewer_data(groups: &[Group], per_group: usize) -> serde_json::Value {
    let mut eps = Vec::new();
    for g in groups {
        for e in trajectory_panels(&g.episodes, per_group.max(1)) {
            let m = &e.final_map;
            let steps = e.steps_taken.min(e.coverage.len());
            eps.push(json!({
                "label": format!("{} on {}: {} #{}", g.method, g.dataset, e.scene, e.index),
                "rows": m.rows, "cols": m.cols, "cell_m": m.cell_m,
                "origin_x": m.origin_x, "origin_z": m.origin_z, "rle": m.rle,
                "start": [e.start.x, e.start.z],
                // Position after each step taken (the record pads to the budget).
                "trajectory": e.trajectory.iter().skip(e.trajectory.len().saturating_sub(e.coverage.len())).take(steps).collect::<Vec<_>>(),
                "coverage": e.coverage[..steps].to_vec(),
            }));
        }
    }
    json!(eps)
}

const STYLE: &str = "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}\
table{border-collapse:collapse;margin:1em 0;font-size:90%}\
td,th{border:1px solid #bbb;padding:3px 8px;text-align:left}th{background:#eee}\
figure{margin:1em 0}svg{max-width:100%;height:auto}\
#viewer canvas{border:1px solid #999;image-rendering:pixelated}\
#viewer input[type=range]{width:600px}";

/// The viewer: decodes an episode's final map (run-length classes) onto a
/// canvas cropped to what is not plain unexplored, and draws the path up
/// to the slider's step with the agent there.
const SCRIPT: &str = r#"
const COLOURS = [null, [180,215,240], [60,60,60], [250,160,40], [120,190,120], [236,226,240]];
const episodes = JSON.parse(document.getElementById('episodes').textContent);
const canvas = document.getElementById('map'), ctx = canvas.getContext('2d');
const slider = document.getElementById('step'), pick = document.getElementById('episode');
const label = document.getElementById('at');
let ep = null, base = null, crop = null, scale = 1;
function decode(e) {
  const cells = new Uint8Array(e.rows * e.cols);
  let i = 0;
  for (const [k, n] of e.rle) { cells.fill(k, i, i + n); i += n; }
  let r0 = e.rows, r1 = -1, c0 = e.cols, c1 = -1;
  for (let j = 0; j < cells.length; j++) if (cells[j] !== 0) {
    const r = Math.floor(j / e.cols), c = j % e.cols;
    r0 = Math.min(r0, r); r1 = Math.max(r1, r); c0 = Math.min(c0, c); c1 = Math.max(c1, c);
  }
  if (r1 < 0) { r0 = 0; r1 = e.rows - 1; c0 = 0; c1 = e.cols - 1; }
  return {cells, r0, c0, h: r1 - r0 + 1, w: c1 - c0 + 1};
}
function load(k) {
  ep = episodes[k];
  const d = decode(ep);
  crop = d;
  scale = Math.max(1, Math.floor(520 / Math.max(d.w, d.h)));
  canvas.width = d.w * scale; canvas.height = d.h * scale;
  const img = ctx.createImageData(d.w, d.h);
  for (let r = 0; r < d.h; r++) for (let c = 0; c < d.w; c++) {
    const col = COLOURS[d.cells[(r + d.r0) * ep.cols + c + d.c0]] || [255,255,255];
    const o = 4 * (r * d.w + c);
    img.data[o] = col[0]; img.data[o+1] = col[1]; img.data[o+2] = col[2]; img.data[o+3] = 255;
  }
  base = document.createElement('canvas');
  base.width = d.w; base.height = d.h;
  base.getContext('2d').putImageData(img, 0, 0);
  slider.max = Math.max(0, ep.trajectory.length - 1);
  slider.value = 0;
  draw(0);
}
function px(p) {
  return [((p[0] - ep.origin_x) / ep.cell_m - crop.c0) * scale,
          ((p[1] - ep.origin_z) / ep.cell_m - crop.r0) * scale];
}
function draw(k) {
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(base, 0, 0, canvas.width, canvas.height);
  ctx.strokeStyle = '#c02020'; ctx.lineWidth = 2; ctx.beginPath();
  const s = px(ep.start); ctx.moveTo(s[0], s[1]);
  for (let j = 0; j <= k && j < ep.trajectory.length; j++) { const q = px(ep.trajectory[j]); ctx.lineTo(q[0], q[1]); }
  ctx.stroke();
  const a = k < ep.trajectory.length ? px(ep.trajectory[k]) : s;
  ctx.fillStyle = '#108020'; ctx.beginPath(); ctx.arc(a[0], a[1], 5, 0, 2 * Math.PI); ctx.fill();
  const cov = ep.coverage.length ? ep.coverage[Math.min(k, ep.coverage.length - 1)] : 0;
  label.textContent = 'step ' + (k + 1) + ' of ' + ep.trajectory.length + ', coverage ' + cov.toFixed(3);
  return a;
}
episodes.forEach((e, k) => { const o = document.createElement('option'); o.value = k; o.textContent = e.label; pick.appendChild(o); });
pick.addEventListener('change', () => load(+pick.value));
slider.addEventListener('input', () => draw(+slider.value));
if (episodes.length) load(0);
if (location.hash === '#selftest' && episodes.length) {
  const sum = () => { let h = 0; const d = ctx.getImageData(0, 0, canvas.width, canvas.height).data; for (let j = 0; j < d.length; j += 7) h = (h * 31 + d[j]) >>> 0; return h; };
  slider.value = 0; slider.dispatchEvent(new Event('input'));
  const first = {at: draw(+slider.value), pixels: sum(), text: label.textContent};
  slider.value = slider.max; slider.dispatchEvent(new Event('input'));
  const last = {at: draw(+slider.value), pixels: sum(), text: label.textContent};
  const moved = first.pixels !== last.pixels && (first.at[0] !== last.at[0] || first.at[1] !== last.at[1]);
  document.getElementById('selftest').textContent = JSON.stringify({episodes: episodes.length, moved, first: first.text, last: last.text});
}
"#;

/// Writes `out/index.html`: the tables of `table_md`, the SVG figures
/// `figures` (names of files in `out` without `.svg`) inline, and the
/// viewer over `per_group` episodes of each group.
///
/// # Errors
/// A figure that cannot be read, or the page that cannot be written.
pub(crate) fn write(
    out: &Path,
    table_md: &str,
    groups: &[Group],
    figures: &[String],
    per_group: usize,
) -> Result<()> {
    let mut body = String::from("<h1>Exploration report</h1>\n");
    body += &markdown(table_md);
    body += "<h2>Figures</h2>\n";
    for name in figures {
        let p = out.join(format!("{name}.svg"));
        let svg =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        // The figure's own XML prologue has no place inside HTML.
        let svg = svg.trim_start_matches(|c| c != '<');
        let svg = if svg.starts_with("<?xml") {
            svg.split_once("?>").map_or(svg, |(_, rest)| rest)
        } else {
            svg
        };
        body += &format!(
            "<figure>{svg}<figcaption>{}</figcaption></figure>\n",
            escape(name)
        );
    }
    let data = viewer_data(groups, per_group);
    // `</` cannot end the script element early inside JSON text.
    let data = serde_json::to_string(&data)?.replace("</", "<\\/");
    body += "<h2>Episodes</h2>\n<div id=\"viewer\"><p><select id=\"episode\"></select> \
             <span id=\"at\"></span></p><p><input type=\"range\" id=\"step\" min=\"0\" max=\"0\" value=\"0\"></p>\
             <canvas id=\"map\" width=\"10\" height=\"10\"></canvas>\
             <p>Final map of the episode (explored free, obstacles, frontier, cells visited; \
             faint: explorable but missed), the path up to the step the slider picks, and the agent there.</p></div>\n\
             <pre id=\"selftest\"></pre>\n";
    let page = format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>Exploration report</title>\
         <style>{STYLE}</style></head><body>\n{body}\
         <script type=\"application/json\" id=\"episodes\">{data}</script>\n<script>{SCRIPT}</script>\n</body></html>\n"
    );
    crate::write_atomic(&out.join("index.html"), page.as_bytes())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn tables_become_html_tables_and_text_is_escaped() {
        let md = "| A | B |\n|---|---|\n| x<y | `c` |\n\nA note & more.\n";
        let h = markdown(md);
        assert_eq!(
            h,
            "<table>\n<tr><th>A</th><th>B</th></tr>\n<tr><td>x&lt;y</td><td><code>c</code></td></tr>\n</table>\n<p>A note &amp; more.</p>\n"
        );
    }
}
