# controller=none: fields, defaults and ranges in the schema of aotorch/controllers/ (none_schema)
defaults:
  - none_schema
  - _self_
