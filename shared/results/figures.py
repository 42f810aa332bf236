"""Figure layout for the report's and the analysis' PNGs: margins fixed in inches.

``Figure.tight_layout`` measures every tick label with a renderer before the figure is drawn,
then the save draws it all again: a third of the report's time (0.85 of 2.5 s for a Case I
report, measured on the 2-core development machine). The panels here have titles, tick labels
of a few characters (matplotlib switches to an offset or a power of ten beyond that) and one
label per axis, so margins fixed in inches fit them at any figure size, drawn once.
"""

from __future__ import annotations

from matplotlib.figure import Figure

# inches: y tick labels and label; the right edge; x tick labels and label; an axes' title
LEFT, RIGHT, BOTTOM, TITLE = 0.95, 0.25, 0.6, 0.4
SUPTITLE = 0.35  # above the axes' titles, for a figure's title [in]
GAP_X = 1.0  # between panels side by side: the right one's y tick labels and label [in]


def layout(fig: Figure, *, rows: int, cols: int = 1, xlabels: bool = False,
           suptitle: bool = False) -> None:
    """Place ``rows`` × ``cols`` panels with the fixed margins.

    ``xlabels``: every row shows its x tick labels and label (no shared x), so the vertical gap
    holds them as well as the next row's title.
    """
    width, height = fig.get_size_inches()
    top = TITLE + (SUPTITLE if suptitle else 0.0)
    panel_h = (height - top - BOTTOM - (rows - 1) * (TITLE + (BOTTOM if xlabels else 0.15)))
    panel_w = width - LEFT - RIGHT - (cols - 1) * GAP_X
    if panel_h <= 0 or panel_w <= 0:
        raise ValueError(f"a {width:g} x {height:g} in figure is too small for {rows} x {cols} "
                         "panels")
    gap_h = TITLE + (BOTTOM if xlabels else 0.15)
    fig.subplots_adjust(left=LEFT / width, right=1.0 - RIGHT / width, bottom=BOTTOM / height,
                        top=1.0 - top / height, hspace=gap_h / (panel_h / rows),
                        wspace=GAP_X / (panel_w / cols))
