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
