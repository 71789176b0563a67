# controller=integrator: fields, defaults and ranges in the schema of aotorch/controllers/ (integrator_schema)
defaults:
  - integrator_schema
  - _self_
