"""The commands, one thin module each (``data``, ``model``, ``train``, ``report``,
``export``): parse, call the stage, print, exit codes; ``config`` (the structured-config
schemas and the translation of a composed config into checked settings) and ``common``
(the Hydra entry point, the one handler of errors a user can cause). With
``hydra_plugins/``, the only place that sees Hydra and the config files; no module of the
package imports from here. May import every floor below.
"""
