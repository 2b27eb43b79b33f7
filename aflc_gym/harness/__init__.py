"""The reproduction and validation harness around the library.

The commands that reproduce the paper's tables and measure the models, each
an ``aflc-gym`` subcommand: ``benchmark`` (:mod:`.benchmark`), ``validate``
(real cat soleus, :mod:`.validate`), ``accuracy`` (against OpenSim,
:mod:`.accuracy`, with the oracle :mod:`.oracle`), ``speed`` and
``env-speed`` (against OpenSim, MuJoCo and MyoSuite, :mod:`.speed`,
:mod:`.env_speed`). ``import aflc_gym`` imports none of them.
"""
