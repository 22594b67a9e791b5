"""Shared by the benchmark scripts: print a Markdown table and keep it under out/bench."""

import os


def emit_table(rows: list[str], out_dir: str, name: str) -> str:
    """Print the table rows and write them to OUT_DIR/NAME; returns the text."""
    text = "\n".join(rows) + "\n"
    print(text)
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, name), "w") as f:
        f.write(text)
    return text


def real_data() -> str:
    """The real photo sets: $RECON_REAL_DATA, else ../shared/data/real beside the checkout, else
    /work/shared/data/real (where a worktree under /work/wt/ finds them); as tests/conftest.py."""
    here = os.path.dirname(os.path.abspath(__file__))
    for d in (os.environ.get("RECON_REAL_DATA"), os.path.join(here, "..", "..", "shared", "data", "real"),
              "/work/shared/data/real"):
        if d and os.path.isdir(d):
            return d
    return os.path.join(here, "..", "..", "shared", "data", "real")
