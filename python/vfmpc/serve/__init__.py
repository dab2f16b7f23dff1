"""``vfmpc serve``: a local web page where a person clicks the pixel to move and its goal,
picks a method, and watches the robot plan and push (the paper's interface).

``app`` (the Starlette app and its JSON API, docs/SERVE.md), ``scenes`` (what the page offers
and what clicks on it mean), ``episodes`` (the queue, the worker thread, live state and
pictures), ``guard`` (the cross-site checks: Host, Origin, Content-Type), ``errors`` (the
400s and how they quote the client's JSON), ``cli`` (the command), ``static/`` (the page:
plain HTML, CSS and JS).
Imports nothing heavy itself, so ``vfmpc --help`` stays quick.
"""
