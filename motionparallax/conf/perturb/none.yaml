# The body as it was trained: no change.
name: none
value: null
