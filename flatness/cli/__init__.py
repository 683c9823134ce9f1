"""The commands, one thin module each (``data``, ``model``, ``train``, ``report``,
``export``): parse, call the stage, print, exit codes. The only place that sees Hydra and
the config files; no other module of the package imports from here."""
