"""The live capture view: a fit of the latest readings kept up to date while they arrive
(:mod:`~bayescal.live.session`), the next orientation to record (:mod:`~bayescal.live.suggest`), and
the local web page that shows them (:mod:`~bayescal.live.server`, ``page.html``). Imports the
readings, fitting and model layers; ``device.capture`` and the CLI feed it."""
