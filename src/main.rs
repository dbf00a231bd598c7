fn main() {
    println!("facecal");
}
