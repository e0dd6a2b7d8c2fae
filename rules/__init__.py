"""Rule-set files; installed as the package data ``ca_env.rulesets``."""
