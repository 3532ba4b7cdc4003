"""What the process needs from its JIT backend: a working libLLVM (selected before drjit
loads) and Dr.Jit settings without a Python binding."""
