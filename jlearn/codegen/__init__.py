"""Code generation: a traced function evaluated element by element, on lane vectors
(`scalarize`: how the GPU kernel runs one model per thread) or written out as C++ and built
once (`cgen`: the CPU kernel). LWPR's fused kernels are written through it; it imports
nothing else of jlearn."""
