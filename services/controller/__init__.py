"""Controller service: the semantic MPC (SMPC) of the paper, sec. III-A and IV-B.

Public in-process API (no bus needed; the distillation pipeline rolls out with it):

- ``services.controller.smpc.SemanticMPC(config: ControllerConfig | None = None,
  solver: str | None = None, rescue_solver: str | None = None, rescue_max_iter: int = 100)``:
  builds the NLP solver once (and the rescue solver, tried once after a failed solve; none by
  default, in-process and in the node). Override a config field, such as the obstacle
  ellipses' ``heading_margin_rad``, with ``load_config(heading_margin_rad=0.1)``.
  ``make_step(ego: EgoState, objects: ObjectList, route: Route,
  strategy: Strategy | None = None) -> ControlCommand`` solves one tick (None = nominal
  configuration) and never raises; ``reset()`` forgets the previous plan (new episode);
  ``builds`` counts solver builds (1); ``time_budget_ms`` (None by default: deterministic).
  A test in ``tests/controller/canned.py`` shows a closed-loop rollout.
- ``services.controller.smpc.simulate_step(ego, cmd, dt_s, tick) -> EgoState``: the same
  bicycle model, one tick ahead (for simple closed loops).
- ``services.controller.switching.SustainedActivation(hold_s=3.0)``: sigma_t and eq. 12;
  ``on_trigger(TriggerEvent)``, ``on_decision(StrategyDecision)``,
  ``add_trigger(effective_s, filtered)``, ``add_decision(effective_s, strategy)``,
  ``update(t_s) -> Activation(sigma, strategy, ...)``, ``reset()``.
- ``services.controller.config.load_config(path=None, **overrides) -> ControllerConfig``:
  the validated templates file (default ``services/controller/templates.toml``).
- ``services.controller.solvers.SOLVERS``: the solver registry (``fatrop``, ``fatrop_jit``:
  the shipped templates' choice, ``ipopt``, ``ipopt_jit``); ``register_solver(name)`` adds one.
"""
