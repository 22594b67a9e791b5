"""`recon label`: the browser tool that writes labels.json (see :mod:`recon.labeltool.server`)."""
