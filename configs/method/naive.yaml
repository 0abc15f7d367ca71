# LWPR gives the initial solution when it predicts there; LM as in lm (the chapter's baseline).
name: naive
method: naive
