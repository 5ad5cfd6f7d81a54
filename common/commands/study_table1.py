"""``sgi study table1 MESH --out DIR``: loss and protection, the paper's Table 1.

GI 256 x 256 against a 3-layer SGI 128/128/256, at total budgets (source and
FEC together) of 0.40-0.55 bits per pixel over 65,536 pixels, under
Gilbert-Elliott loss, with equal and unequal error protection.
"""

from __future__ import annotations

from ..errors import SGIError

DEFAULT_BPP = (0.40, 0.45, 0.50, 0.55)
DEFAULT_LOSS = (0.02, 0.05, 0.12, 0.20)


def register(studies) -> None:
    """Add ``table1`` to the ``sgi study`` subcommands."""
    from . import add_cache_argument
    from .param import add_cut_arguments

    p = studies.add_parser(
        "table1",
        help="loss and protection: GI against SGI under EEP and UEP (the paper's Table 1)",
        description=(
            "Encode MESH as GI 256x256 and as a 3-layer SGI 128/128/256, protect each with "
            "equal and unequal Reed-Solomon protection at every total budget, send the blocks "
            "through seeded Gilbert-Elliott loss and measure 10 log10(1/d_H) of the decodes. "
            "Writes table1.csv, table1.md and table1.png into --out."
        ),
    )
    add_cut_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="directory for CSV, table, plot")
    add_cache_argument(p)
    p.set_defaults(func=run)


def run(args):
    raise SGIError("sgi study table1 is not implemented yet")
