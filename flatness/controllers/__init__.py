"""Controllers: every controller the project designs, learns from or measures against, in
one room on two floors.

On the plant's floor (1: they need only the simulated stand, and the simulator's log needs
the factory PI):

==============  ============================================================================
``pi``          the factory PI (:class:`PIParams`, :class:`PIController`), the quiet and the
                re-tuned PI (:func:`quiet_pi_params`, :func:`retuned_pi_params`)
``integral``    integral control on the setup model (:class:`IntegralController`)
``oracle``      a one-step MPC on the plant's true state (:class:`OneStepMPC`)
``protocol``    :class:`Controller`: a policy in physical units, however it was made
==============  ============================================================================

On the models' floor (3: they are built on the dynamics models and the networks):

==============  ============================================================================
``mpc``         the learned MPC (:class:`LearnedMPC`), its design from the log
                (:func:`design_mpc` → :class:`DesignedMPC`) and its config (``algo=mpc``)
``residual``    a bounded learned correction on the learned MPC (``algo.residual``)
``teacher``     the learned MPC labelling an actor's batches (``algo.teacher``)
``handover``    the head end and the handover of steady rolling, holding, as exported
==============  ============================================================================

Trained actors (the loss's actor network, the behaviour clone of a mill's logged controller)
are made by training (:mod:`flatness.training.agent`) and are not kept here; they offer
the same :class:`Controller` protocol.

May import: ``pi``, ``integral``, ``oracle`` and ``protocol`` the ground floor and ``plant``;
the others also ``data``, ``models`` and ``envs``. This package imports none of its modules,
so that the plant's log can use the factory PI without the models.
"""
