/* STM32F446RE (NUCLEO-F446RE): 512 KiB flash at 0x08000000 holds the code and the weights,
   128 KiB SRAM1+SRAM2 at 0x20000000 the data, bss and stack. */
MEMORY
{
  FLASH : ORIGIN = 0x08000000, LENGTH = 512K
  RAM   : ORIGIN = 0x20000000, LENGTH = 128K
}
