"""Any Gymnasium env with vector observations and continuous actions as a domain: a
labelling function and start functions named as `module:function`, and a dynamics
ensemble learnt from random-policy episodes (`rqst run gym --help`)."""
