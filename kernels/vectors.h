/*
 * Vector loads, stores and conversions as plain loads, stores and casts (pairsum.h and
 * lddmm.cl), not OpenCL's vloadN, vstoreN and convert_<type>N.
 *
 * Those builtins are calls into PoCL's built-in library, which a PoCL built for many CPUs
 * ("distro") picks by the host's instruction set, while the kernel itself is compiled for
 * the CPU that LLVM names. Where the two disagree (PoCL 3.0 from PyPI on AMD Zen 4: the
 * AVX-512 library, the kernel compiled for znver3, which has no AVX-512), a 512-bit vector
 * crosses a call whose two sides pass it differently, and LLVM aborts, hangs or leaves the
 * kernel out of the program. A load through a pointer to a vector type, a store through it
 * and __builtin_convertvector are the same operations in LLVM's own instructions: nothing
 * is called. The pointed-to types are aligned as their lanes are, as vloadN requires.
 *
 * The includer defines VW (the lanes), CAT, real_t; T below is real, double or long.
 */
#ifndef VECTORS_H
#define VECTORS_H

typedef real_t __attribute__((ext_vector_type(VW), aligned(sizeof(real_t)))) realv_u;
typedef double __attribute__((ext_vector_type(VW), aligned(sizeof(double)))) doublev_u;
typedef long __attribute__((ext_vector_type(VW), aligned(sizeof(long)))) longv_u;

/* vloadVW(i, p) and vstoreVW(v, i, p) for p a pointer to T in address space S (__global
 * or __private) */
#define VLOAD_AS(S, T, i, p) (*(const S CAT(T, v_u) *)((p) + (size_t)(i) * VW))
#define VSTORE_AS(S, T, v, i, p) (*(S CAT(T, v_u) *)((p) + (size_t)(i) * VW) = (v))

/* convert_<T>VW(x): rounding as convert_ rounds, to nearest between floating types and
 * toward zero from floating to integer */
#define CONVERT(T, x) __builtin_convertvector((x), CAT(T, VW))

#endif
