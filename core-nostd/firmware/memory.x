/* QEMU mps2-an386 (ARM MPS2 FPGA image AN386, Cortex-M4): 4 MiB SSRAM1 at 0 holds the code and
   read-only data (the weights), 4 MiB SSRAM2/3 at 0x20000000 the data, bss and stack. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
