/* Prototype, not part of the engine: the decoders' last conv (3x3, 64 -> 12, 64x64, padding 1)
 * on Intel AMX tiles as an implicit GEMM in "bf16x3" (each f32 operand split into a bf16 high
 * part and a bf16 residual; hi*hi + lo*hi + hi*lo accumulated in f32), against a f64 direct sum.
 * It prints the largest absolute error and the time per image. docs/DESIGN.md quotes it.
 *
 *   gcc -O3 -march=native scripts/amx/conv3x3_bf16x3.c -o /tmp/amx_conv -lm && /tmp/amx_conv
 *
 * Needs a CPU with AMX-BF16 and Linux >= 5.16 (arch_prctl ARCH_REQ_XCOMP_PERM). */
#include <immintrin.h>
#include <stdio.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>
#include <math.h>
#include <unistd.h>
#include <sys/syscall.h>
#include <time.h>
#define CIN 64
#define COUT 12
#define H 64
#define W 64
#define WP (W+2)
#define HP (H+2)
typedef struct { uint8_t palette_id, start_row; uint8_t r[14]; uint16_t colsb[16]; uint8_t rows[16]; } cfg_t;
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+1e-9*t.tv_nsec;}
static uint16_t bf(float f){ __m128bh r=_mm_cvtneps_pbh(_mm_set1_ps(f)); uint16_t o; memcpy(&o,&r,2); return o; }
static float fb(uint16_t b){ uint32_t u=(uint32_t)b<<16; float f; memcpy(&f,&u,4); return f; }
float x[CIN*H*W], w[COUT*CIN*9], bias[COUT], out[COUT*H*W];
double ref[COUT*H*W];
uint16_t Phi[(CIN/2)*HP*WP*2], Plo[(CIN/2)*HP*WP*2];
uint16_t Ahi[9][CIN/32][16][32], Alo[9][CIN/32][16][32];
float Cbuf[4][16][16];
void pack_input(){
  memset(Phi,0,sizeof Phi); memset(Plo,0,sizeof Plo);
  for(int c=0;c<CIN;c++) for(int y=0;y<H;y++) for(int xx=0;xx<W;xx++){
    float v=x[(c*H+y)*W+xx]; uint16_t h=bf(v); uint16_t l=bf(v-fb(h));
    size_t i=(((size_t)(c/2)*HP+y+1)*WP+xx+1)*2+(c&1); Phi[i]=h; Plo[i]=l; }
}
void conv(){
  for(int y=0;y<H;y++){
    _tile_zero(0);_tile_zero(1);_tile_zero(2);_tile_zero(3);
    for(int t=0;t<9;t++){ int ky=t/3,kx=t%3;
      for(int ch=0;ch<CIN/32;ch++){
        _tile_loadd(4,Ahi[t][ch],64); _tile_loadd(5,Alo[t][ch],64);
        size_t base=(((size_t)(ch*16)*HP+y+ky)*WP+kx)*2;
        long stride=(long)HP*WP*2*2;
#define SEG(S) { _tile_loadd(6,Phi+base+(S)*32,stride); _tile_dpbf16ps(S,4,6); _tile_dpbf16ps(S,5,6); _tile_loadd(7,Plo+base+(S)*32,stride); _tile_dpbf16ps(S,4,7);} 
        SEG(0) SEG(1) SEG(2) SEG(3)
      }
    }
    _tile_stored(0,Cbuf[0],64);_tile_stored(1,Cbuf[1],64);_tile_stored(2,Cbuf[2],64);_tile_stored(3,Cbuf[3],64);
    for(int s=0;s<4;s++) for(int co=0;co<COUT;co++) for(int j=0;j<16;j++) out[(co*H+y)*W+s*16+j]=Cbuf[s][co][j]+bias[co];
  }
}
int main(){
  if(syscall(SYS_arch_prctl,0x1023,18)) return 1;
  srand(1);
  for(int i=0;i<CIN*H*W;i++) x[i]= (rand()%3==0)?0.f:(float)rand()/RAND_MAX;
  for(int i=0;i<COUT*CIN*9;i++) w[i]=((float)rand()/RAND_MAX-0.5f)*0.2f;
  for(int i=0;i<COUT;i++) bias[i]=0.1f*i;
  memset(Ahi,0,sizeof Ahi); memset(Alo,0,sizeof Alo);
  for(int t=0;t<9;t++) for(int ch=0;ch<CIN/32;ch++) for(int co=0;co<COUT;co++) for(int j=0;j<32;j++){
    float v=w[(co*CIN+ch*32+j)*9+t]; uint16_t h=bf(v); Ahi[t][ch][co][j]=h; Alo[t][ch][co][j]=bf(v-fb(h)); }
  cfg_t c; memset(&c,0,sizeof c); c.palette_id=1; for(int i=0;i<8;i++){c.colsb[i]=64;c.rows[i]=16;} _tile_loadconfig(&c);
  for(int co=0;co<COUT;co++) for(int y=0;y<H;y++) for(int xx=0;xx<W;xx++){ double s=bias[co];
    for(int ci=0;ci<CIN;ci++) for(int ky=0;ky<3;ky++) for(int kx=0;kx<3;kx++){ int iy=y+ky-1, ix=xx+kx-1; if(iy<0||iy>=H||ix<0||ix>=W) continue;
      s+=(double)w[((co*CIN+ci)*3+ky)*3+kx]*x[(ci*H+iy)*W+ix]; } ref[(co*H+y)*W+xx]=s; }
  pack_input(); conv();
  double me=0, mag=0; for(int i=0;i<COUT*H*W;i++){ double e=fabs(out[i]-ref[i]); if(e>me) me=e; if(fabs(ref[i])>mag) mag=fabs(ref[i]); }
  printf("max abs err %.3e (max |out| %.3f)\n", me, mag);
  int R=200; double t0=now(); for(int r=0;r<R;r++){ pack_input(); conv(); } double t1=now();
  double t2=now(); for(int r=0;r<R;r++){ conv(); } double t3=now();
  printf("per image: pack+conv %.3f ms, conv only %.3f ms\n", (t1-t0)/R*1e3, (t3-t2)/R*1e3);
  _tile_release(); return 0; }
