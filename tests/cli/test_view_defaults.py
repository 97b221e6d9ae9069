"""The live page's defaults that ``bayescal.cli.view`` writes out (so that building the parser does not import the
server) are the server's own."""

from bayescal.cli import view
from bayescal.live import server


def test_view_defaults_are_the_servers():
    assert (view.DEFAULT_PORT, view.DEFAULT_HOST) == (server.DEFAULT_PORT, server.DEFAULT_HOST)
