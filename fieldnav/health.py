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
        return f"status {w} counter gaps {st.get('counter_gaps', 0)} ({st.get('missed_packets', 0)} missed)"
    if kind == "dwm1001":
        anchors = st.get("anchors") or []
        return f"{len(anchors)} anchors ({','.join(anchors)}) qf {_num(st.get('quality'), 'd')} {st.get('mode', '')}".strip()
    return ""
