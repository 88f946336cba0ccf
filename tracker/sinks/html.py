"""The HTML toolkit every report uses: one stylesheet, escaping, figures, numbers, media.

The run, compare, sweep, UMBmark and reproduce reports are each one self-contained
file: every PNG is inlined as a data URI (:func:`embed_png`), the stylesheet is
:data:`STYLESHEET`, and nothing is fetched from anywhere. A video or a recording
beside the report is referenced by a relative link (:func:`media_section`): too big
to inline, and the report says how to open it.

Tables fit a 1280 px window: the page is at most 1360 px wide, cells wrap (numbers
keep their units on one line), and wide tables shrink their font rather than scroll.
"""

from __future__ import annotations

import base64
import html as _html
import math
from collections.abc import Sequence
from pathlib import Path

STYLESHEET = """
:root{--fg:#222;--muted:#666;--line:#e3e3e3;--ok:#1b7a3a;--bad:#b00020;--warn:#a86200;
--bg-ok:#e8f5ec;--bg-bad:#fdecee;--bg-warn:#fff4e0;--link:#1f6fb4}
*{box-sizing:border-box}
body{font-family:-apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,sans-serif;color:var(--fg);
max-width:1360px;margin:0 auto;padding:1.5em 1.5em 4em;line-height:1.45;font-size:15px;
overflow-wrap:break-word}
h1{font-size:1.6em;margin:.2em 0 .1em}h2{font-size:1.25em;margin:1.8em 0 .5em;padding-bottom:.2em;
border-bottom:1px solid var(--line)}h3{font-size:1.05em;margin:1.2em 0 .4em}
a{color:var(--link)}
.sub{color:var(--muted);margin:0 0 1em}
nav{font-size:.9em;margin:.5em 0 1em}nav a{margin-right:1em;text-decoration:none;
display:inline-block}
.banner{padding:.7em 1em;border-radius:6px;margin:1em 0;font-weight:600}
.banner.ok{background:var(--bg-ok);color:var(--ok)}.banner.bad{background:var(--bg-bad);color:var(--bad)}
.banner.warn{background:var(--bg-warn);color:var(--warn)}
.banner pre{font-weight:normal;white-space:pre-wrap;margin:.4em 0 0;background:none;padding:0}
.cards{display:flex;flex-wrap:wrap;gap:.7em;margin:1em 0}
.card{border:1px solid var(--line);border-radius:6px;padding:.5em .9em;min-width:9.5em}
.card .v{font-size:1.3em;font-weight:600}.card .k{font-size:.8em;color:var(--muted)}
.card.bad{border-color:#e8a0a8;background:var(--bg-bad)}.card.ok{border-color:#a9d8b8}
table{border-collapse:collapse;max-width:100%;font-size:.92em;margin:.5em 0}
table th,table td{border-bottom:1px solid var(--line);padding:.28em .6em;text-align:left;
vertical-align:top;overflow-wrap:normal;word-break:normal}
table th{background:#f6f7f9;font-weight:600}
table.metrics{width:100%}
table.wide{font-size:.8em}table.wide th,table.wide td{padding:.25em .4em}
table tr.group td{background:#eef1f5;font-weight:600;color:#334;padding-top:.5em}
td.val,td.num{font-variant-numeric:tabular-nums}td.num{text-align:right}
.nowrap{white-space:nowrap}
td.exp,.exp{color:var(--muted);font-size:.92em}
code{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.85em;color:#555;
overflow-wrap:anywhere}
table.metrics code{display:block;margin-top:.05em;color:#777;font-size:.78em}
.badge{display:inline-block;font-size:.78em;font-weight:600;padding:.05em .45em;border-radius:4px;
margin-left:.4em}.badge.ok{background:var(--bg-ok);color:var(--ok)}
.badge.bad{background:var(--bad);color:#fff}.badge.warn{background:var(--bg-warn);color:var(--warn)}
.bound{display:block;font-size:.8em;color:var(--muted)}
figure{margin:1.2em 0 2em}figure img,img{max-width:100%;height:auto}
figure img{border:1px solid var(--line);border-radius:4px}
figcaption{font-size:.9em;color:var(--muted);margin-top:.3em}
video{max-width:100%;height:auto;background:#000;border-radius:4px}
pre{background:#f6f7f9;padding:1em;overflow:auto;border-radius:4px;font-size:.85em;
white-space:pre-wrap}
details summary{cursor:pointer;color:var(--link)}
.error{color:var(--bad)}
.note{border-left:4px solid #c9b458;background:#f6f3e8;padding:.4em 1em;margin:.6em 0}
.seed{background:#f6f3e8;border-left:4px solid #c9b458;padding:.4em 1em}
.wrong{background:#fbeaea;border-left:4px solid #c0392b;padding:.4em 1em}
.ours{background:#eaf4ea;border-left:4px solid #2e8b57;padding:.4em 1em}
"""


def esc(text) -> str:
    """``text`` (any object, as str) escaped for HTML text and attribute values."""
    return _html.escape(str(text), quote=True)


def anchor(title: str) -> str:
    """An id for a section heading: lower case, non-alphanumerics as '-'."""
    return "".join(ch if ch.isalnum() else "-" for ch in title.lower()).strip("-")


def embed_png(path: str | Path, alt: str = "") -> str:
    """An <img> with the PNG inlined as a base64 data URI (the page needs no other file)."""
    path = Path(path)
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{esc(alt or path.stem)}">'


def figure_html(path_or_error: str | Path, caption: str = "", alt: str = "") -> str:
    """A <figure> with the embedded PNG and a caption; an error string shows as an error."""
    if isinstance(path_or_error, str):
        return f'<p class="error">This plot could not be drawn: {esc(path_or_error)}</p>'
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    return f"<figure>{embed_png(path_or_error, alt)}{cap}</figure>"


def page(title: str, sections: Sequence[tuple[str, str]], *, subtitle: str = "",
         banner: str = "", intro: str = "") -> str:
    """A complete, self-contained HTML document in the project's one stylesheet.

    Args:
      title: the <h1> and <title>.
      sections: (heading, body HTML) pairs, in order; each gets an <h2> and a link in
        the navigation bar. Bodies are inserted as given (escape your own text).
      subtitle: a line of plain text under the title.
      banner: HTML between the title and the navigation (a status banner).
      intro: HTML after the navigation, before the first section.
    """
    nav = " ".join(f'<a href="#{anchor(h)}">{esc(h)}</a>' for h, _ in sections)
    body = "".join(f'<section id="{anchor(h)}"><h2>{esc(h)}</h2>{b}</section>'
                   for h, b in sections)
    sub = f'<p class="sub">{esc(subtitle)}</p>' if subtitle else ""
    return ("<!doctype html><html lang='en'><head><meta charset='utf-8'>"
            "<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{esc(title)}</title><style>{STYLESHEET}</style></head><body>"
            f"<h1>{esc(title)}</h1>{sub}{banner}<nav>{nav}</nav>{intro}{body}</body></html>")


# ---- numbers and words ------------------------------------------------------------------


def yes_no(value) -> str:
    """A boolean as a word: "yes" / "no" ("—" for None)."""
    if value is None:
        return "—"
    return "yes" if value else "no"


def fmt(value, unit: str = "", digits: int = 4, *, signed: bool = False,
        missing: str = "—") -> str:
    """A value as plain text for a page: numbers to ``digits`` significant figures.

    Booleans are words (yes/no), None and non-finite numbers ``missing``, integers
    exact, other floats ``%.{digits}g`` (with a sign if ``signed``); ``unit`` follows
    after a space. Strings pass through (escape them where they go into HTML).
    """
    if value is None:
        return missing
    if isinstance(value, bool):
        return yes_no(value)
    if isinstance(value, int):
        text = f"{value:+d}" if signed else f"{value:d}"
    elif isinstance(value, float):
        if not math.isfinite(value):
            return missing
        text = f"{value:+.{digits}g}" if signed else f"{value:.{digits}g}"
    else:
        return str(value)
    return f"{text} {unit}" if unit else text


def fmt_key_value(value) -> str:
    """A scenario value as a sweep shows it (a key's setting): 0.5, 3, true/false, "ice"."""
    if isinstance(value, bool):
        return "true" if value else "false"  # as written in TOML and on --vary
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def pct(share, digits: int = 1) -> str:
    """A share in [0, 1] as a percentage ("—" for None)."""
    if share is None or (isinstance(share, float) and not math.isfinite(share)):
        return "—"
    return f"{100 * share:.{digits}f} %"


# ---- media beside the report ----------------------------------------------------------------


def media_section(out_dir: str | Path, *, video: str = "video.mp4",
                  recording: str = "run.rrd") -> str:
    """The video as a <video> element and the recording linked, for whichever exists.

    Both are referenced relative to the report (they sit beside it in ``out_dir``);
    returns "" when neither exists.
    """
    out_dir = Path(out_dir)
    parts = []
    if (out_dir / video).is_file():
        parts.append(f'<video controls preload="metadata" src="{esc(video)}" '
                     f'width="960"></video><p class="sub">The video: <a href="{esc(video)}">'
                     f"{esc(video)}</a> (H.264; it plays in real time).</p>")
    if (out_dir / recording).is_file():
        parts.append(f'<p>The rerun recording: <a href="{esc(recording)}">{esc(recording)}</a> '
                     "(every signal on the <code>sim_time</code> and <code>step</code> "
                     "timelines, the world's floor and patches as geometry). To open it, "
                     "install the viewer and pass it the file:</p><pre>pip install rerun-sdk\n"
                     f"rerun {esc(recording)}</pre>")
    return "".join(parts)
