"""One line of device status for people: the Devices screen and ``fieldnav devices --watch``."""

from __future__ import annotations

import math


def _num(v, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) and not (isinstance(v, float) and not math.isfinite(v)) \
        else "–"


def status_text(kind: str, st: dict) -> str:
    """GNSS fix / satellites / hAcc, IMU status word and counter gaps, UWB anchors and quality."""
    if kind == "ublox":
        return f"fix {st.get('fix')} sv {st.get('num_sv')} hAcc {_num(st.get('h_acc'), '.1f')} m {st.get('protocol') or ''}".strip()
    if kind == "xsens":
        word = st.get("status_word")
        w = f"{word:#010x}" if isinstance(word, int) else "–"
        missed = st.get("missed_packets", 0)
        return f"status {w} gaps {st.get('counter_gaps', 0)}" + (f" ({missed} lost)" if missed else "")
    if kind == "dwm1001":
        anchors = st.get("anchors") or []
        noun = "anchor" if len(anchors) == 1 else "anchors"
        text = f"{len(anchors)} {noun} {','.join(anchors)} qf {_num(st.get('quality'), 'd')} {st.get('mode', '')}"
        return text.replace("  ", " ").strip()
    return ""


def lost_text(kind: str, h: dict) -> str:
    """Why a device went lost: its port closed (unplugged, or the link dropped), or an open
    port went silent (the device stalled, or this host was too busy to read it)."""
    gaps = h.get("gaps") or []
    if gaps and gaps[-1][1] is None:
        return f"{kind} lost: its port closed (unplugged?); reconnecting"
    return f"{kind} lost: no data for {_num(h.get('last_age'), '.0f')} s on an open port (device or host stalled)"


def back_text(kind: str, h: dict, gap: float, reconnects_before: int) -> str:
    """What ended the loss: a reconnect, or data resuming on the same port."""
    if h.get("reconnects", 0) > reconnects_before:
        return f"{kind} back after {gap:.1f} s: reconnected on {h.get('port') or 'its port'}"
    return f"{kind} back after {gap:.1f} s: data resumed on the same port (no reconnect)"
