"""Research diagnostics, not product commands (``docs/architecture.md``): whether the C-step's
predictions hold in the simulator (``realise``), how much of its change the policy can see
(``observability``), the Rough field's scale (``rough_scale``), whether the policy can take
what the planner does (``distil``). Nothing outside this package
imports it (``scripts/check_structure.py``), except ``toolchain.realise``, which keeps the
command the committed results record."""
