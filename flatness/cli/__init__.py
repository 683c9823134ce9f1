"""The commands, one thin module each (``data``, ``model``, ``train``, ``report``,
``export``): parse, call the stage, print, exit codes; ``config`` (the structured-config
schemas and the translation of a composed config into checked settings), ``common``
(the Hydra entry point, the one handler of errors a user can cause) and ``compose`` (the
config composed in code and the stages run from it, for the benchmarks, the tests and a
notebook). With
``hydra_plugins/``, the only place that sees Hydra and the config files; no module of the
package imports from here. May import every floor below.
"""
