/*
 * target_startup.c -- reset and exit of the bare-metal builds on a Cortex-M7
 * (icndm_mpc.control.compiled.target; memory map in target.ld).
 *
 * Reset: copy .data from flash, zero .bss, give the FPU full access (CPACR, CP10 and CP11),
 * call main; then icr_exit reports main's value by semihosting (SYS_EXIT: the application's
 * normal exit for 0, a run-time error otherwise), which also ends qemu. An emulator without
 * semihosting stops on entering icr_exit.
 */
extern unsigned long __data_load[], __data_start[], __data_end[], __bss_start[], __bss_end[];
extern unsigned long __stack_top[];
int main(void);
void Reset_Handler(void);
void icr_exit(int code);

static void fault(void) {
    icr_exit(99);
}

/* The initial stack pointer, reset, and the faults (NMI, HardFault, MemManage, BusFault,
 * UsageFault): a fault ends the run with code 99. */
__attribute__((section(".vectors"), used)) static void (*const vectors[])(void) = {
    (void (*)(void))__stack_top, Reset_Handler, fault, fault, fault, fault, fault,
};

__attribute__((noinline, noreturn)) void icr_exit(int code) {
    /* ADP_Stopped_ApplicationExit, or ADP_Stopped_RunTimeErrorUnknown */
    register int r0 __asm__("r0") = 0x18;
    register int r1 __asm__("r1") = code == 0 ? 0x20026 : 0x20023;
    for (;;) __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
}

__attribute__((noreturn)) void Reset_Handler(void) {
    unsigned long *src = __data_load, *dst = __data_start;
    while (dst < __data_end) *dst++ = *src++;
    for (dst = __bss_start; dst < __bss_end;) *dst++ = 0;
    *(volatile unsigned long *)0xE000ED88UL |= 0xFUL << 20; /* CPACR: CP10, CP11 full */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    icr_exit(main());
}
