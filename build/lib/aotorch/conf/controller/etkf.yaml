# controller=etkf: fields, defaults and ranges in the schema of aotorch/controllers/ (etkf_schema)
defaults:
  - etkf_schema
  - _self_
