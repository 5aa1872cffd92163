"""Controllers: pure maths functions with thin stateful blocks on top."""
