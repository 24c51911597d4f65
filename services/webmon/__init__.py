"""`evfleet monitor --web` and `evfleet report`: the live page and a finished run's self-contained HTML file.

`state` folds what the bus carries into the page's figures (`MonitorState`; `portfolio`: one per site and
their total, `--site '*'`), `app` serves the page
and pushes those figures to every open page (Server-Sent Events), `report` fills the same page with
a finished run's `summary.json` and `trace.csv`. The page's assets (`static/`) ship in the package:
nothing is fetched from the internet, so it works on a site network without one.
"""
